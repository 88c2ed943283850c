"""Fit to Character: a Mesh2Rig trained on the user's own rig (DESIGN.md "Any character"), bpy-free.

The model speaks in template-head motion. A character's rig has other controls, other semantics
(an ARKit head seals at mouthClose = jawOpen, the template at 2 x jawOpen) and other units, so
keying by name crosses its lips. Instead the motion is carried through mesh space:

1. landmarks: the inner-lip centres, corners, points between them and the chin, found on any
   head from its geometry and the motion of its own controls (`detect_landmarks`);
2. a mouth frame on each head (origin between the lip centres, x along the corners, y up, z
   forward, unit = mouth width): template landmark motion, expressed in the template's frame, is
   the same vector of numbers on the character (`features`), inner-lip gaps included, so lips
   that meet on the template meet on the character;
3. the character's Mesh2Rig (paper 3.2, `character_mesh2rig`): random sparse control vectors of *its* rig -> evaluated
   landmarks -> an MLP from landmark features to controls, trained with input noise sigma and a
   mesh-space loss through the differentiable rig (`fit_character`), then a few bounded
   least-squares steps per frame (`CharacterFit.solve`) that make the lip gaps exact.

A rig is a `RigModel`: shape keys (basis + weights @ deltas, what Blender does) followed by
linear-blend skinning of face bones, each turning about one axis through its head.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace

import numpy as np

LANDMARKS: tuple[str, ...] = (
    "lip_upper_center", "lip_lower_center", "lip_corner_left", "lip_corner_right",
    "lip_upper_left", "lip_upper_right", "lip_lower_left", "lip_lower_right", "chin",
)
USER_LANDMARKS = LANDMARKS[:4] + ("chin",)  # the ones a user sets; the points between are derived
GAP_PAIRS: tuple[tuple[str, str], ...] = (
    ("lip_upper_center", "lip_lower_center"),
    ("lip_upper_left", "lip_lower_left"),
    ("lip_upper_right", "lip_lower_right"),
)
GAP_WEIGHT = (400.0, 40.0, 40.0)  # the centre gap decides "lips meet": weigh it far above the rest
MOUTH_MOTION = 0.02  # a control that moves no landmark by 2% of the mouth width is not a mouth control
OPENER_NAMES = ("jawopen", "jaw_open", "jaw open", "mouthopen", "mouth_open", "viseme_aa", "aa", "jaw")


class CharacterFitError(ValueError):
    """The head or its rig cannot be fitted; the message says what is wrong and what to do."""


# ------------------------------------------------------------------------------ the rig model

@dataclass
class RigModel:
    """A character's controls as a function of values: shape keys, then face bones (LBS).

    Positions are in the head object's space; `unit_m` is metres per unit (object scale x scene
    unit), used only to report millimetres. Controls are the keys (in order) then the bones;
    a bone's value is its rotation angle (radians) about `bone_axis` through `bone_pivot`.
    """

    basis: np.ndarray            # (V, 3)
    deltas: np.ndarray           # (K, V, 3)
    key_names: list[str]
    key_range: np.ndarray        # (K, 2) slider min, max
    bone_names: list[str] = field(default_factory=list)
    bone_pivot: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    bone_axis: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    bone_weights: np.ndarray | None = None   # (V, B) normalized as Blender's Armature modifier does
    bone_range: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    unit_m: float = 1.0

    def __post_init__(self):
        self.basis = np.asarray(self.basis, np.float64)
        self.deltas = np.asarray(self.deltas, np.float64).reshape(len(self.key_names), len(self.basis), 3)
        self.key_range = np.asarray(self.key_range, np.float64).reshape(-1, 2)
        self.bone_pivot = np.asarray(self.bone_pivot, np.float64).reshape(-1, 3)
        self.bone_axis = np.asarray(self.bone_axis, np.float64).reshape(-1, 3)
        self.bone_range = np.asarray(self.bone_range, np.float64).reshape(-1, 2)
        if self.bone_weights is None:
            self.bone_weights = np.zeros((len(self.basis), len(self.bone_names)))
        self.bone_weights = np.asarray(self.bone_weights, np.float64).reshape(len(self.basis), len(self.bone_names))

    @property
    def control_names(self) -> list[str]:
        return [f"key:{n}" for n in self.key_names] + [f"bone:{n}" for n in self.bone_names]

    @property
    def n_controls(self) -> int:
        return len(self.key_names) + len(self.bone_names)

    @property
    def ranges(self) -> np.ndarray:
        return np.concatenate([self.key_range, self.bone_range]).reshape(-1, 2)

    def subset(self, vertices: np.ndarray) -> "RigModel":
        """The same rig restricted to some vertices (landmark evaluation needs only those)."""
        v = np.asarray(vertices, np.int64)
        return replace(self, basis=self.basis[v], deltas=self.deltas[:, v], bone_weights=self.bone_weights[v])

    def select(self, controls: np.ndarray) -> "RigModel":
        """The rig with only some of its controls (indices into control_names)."""
        c = np.asarray(controls, np.int64)
        k, nk = c[c < len(self.key_names)], len(self.key_names)
        b = c[c >= nk] - nk
        return replace(self, deltas=self.deltas[k], key_names=[self.key_names[i] for i in k],
                       key_range=self.key_range[k], bone_names=[self.bone_names[i] for i in b],
                       bone_pivot=self.bone_pivot[b], bone_axis=self.bone_axis[b],
                       bone_weights=self.bone_weights[:, b], bone_range=self.bone_range[b])

    def evaluate(self, values: np.ndarray) -> np.ndarray:
        """(N, V, 3) positions for (N, n_controls) values (numpy, float64)."""
        v = np.atleast_2d(np.asarray(values, np.float64))
        nk = len(self.key_names)
        pts = self.basis[None] + np.einsum("nk,kvc->nvc", v[:, :nk], self.deltas)
        for j in range(len(self.bone_names)):
            w = self.bone_weights[:, j]
            moving = np.nonzero(w > 0)[0]
            if not len(moving):
                continue
            rot = _rotations(self.bone_axis[j], v[:, nk + j])                       # (N, 3, 3)
            rel = pts[:, moving] - self.bone_pivot[j]
            turned = np.einsum("nij,nvj->nvi", rot, rel) + self.bone_pivot[j]
            pts[:, moving] += w[moving, None] * (turned - pts[:, moving])
        return pts


def _rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues: (N, 3, 3) rotations by `angles` about the unit `axis` (right-handed)."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3)[None] + s * k[None] + (1 - c) * (k @ k)[None]


def rig_fingerprint(rig: RigModel) -> str:
    """Hash of what the fit depends on (controls, ranges, geometry and motion): a changed rig differs."""
    sha = hashlib.sha256()
    size = max(float(np.ptp(rig.basis, axis=0).max()) if len(rig.basis) else 1.0, 1e-12)  # cm or m hash alike
    sha.update("\n".join(rig.control_names).encode())
    for a, unit in ((rig.ranges, 1.0), (rig.basis, size), (rig.deltas, size), (rig.bone_pivot, size),
                    (rig.bone_axis, 1.0), (rig.bone_weights, 1.0)):
        sha.update(np.round(np.asarray(a, np.float64) / unit * 1e5).astype(np.int64).tobytes())
    return sha.hexdigest()[:16]




# ------------------------------------------------------------------------------ landmarks

@dataclass
class Landmarks:
    """Vertex indices per landmark (a landmark is the mean of its vertices) and how each was found."""

    vertices: dict[str, np.ndarray]
    source: dict[str, str] = field(default_factory=dict)   # "detected", "user", "derived"
    opener: int = -1                                       # control that opens the jaw

    def points(self, pts: np.ndarray) -> np.ndarray:
        """(..., L, 3) landmark positions from (..., V, 3) vertex positions, in LANDMARKS order."""
        return np.stack([pts[..., self.vertices[n], :].mean(-2) for n in LANDMARKS], -2)


def _control_motion(rig: RigModel, c: int, amount: float = 1.0) -> np.ndarray:
    """(V, 3) displacement when control c alone goes to `amount` of its range's far end."""
    lo, hi = rig.ranges[c]
    far = hi if abs(hi) >= abs(lo) else lo
    v = np.zeros((1, rig.n_controls))
    v[0, c] = far * amount
    return rig.evaluate(v)[0] - rig.basis


def find_opener(rig: RigModel) -> int:
    """The control that opens the jaw: by name where one says so, else the one moving the face most in total."""
    names = [n.split(":", 1)[1].lower() for n in rig.control_names]
    for want in OPENER_NAMES:
        for i, n in enumerate(names):
            if n == want or (len(want) > 3 and want in n.replace(" ", "")):
                if np.abs(_control_motion(rig, i)).max() > 0:
                    return i
    # the jaw carries a whole region (chin, lower lip, cheeks): the most motion in total, where a
    # lip closer or a smile moves more at one point perhaps, but far fewer vertices
    motion = [np.linalg.norm(_control_motion(rig, i), axis=1).sum() for i in range(rig.n_controls)]
    if not motion or max(motion) <= 0:
        raise CharacterFitError("the head's rig moves nothing: it has no shape keys or face bones that change it")
    return int(np.argmax(motion))


def detect_landmarks(rig: RigModel, opener: int | None = None) -> Landmarks:
    """Mouth landmarks from the head's geometry and the motion of its jaw opener.

    The inner lips are where the opener tears the surface apart: pairs of vertices close at rest
    of which one moves with the jaw and the other does not. Those pairs trace the mouth line; its
    ends along the line's main axis are the corners, the pairs nearest its middle the centres.
    Up is against the opener's motion, forward from the head's centre to the mouth, left = up x
    forward (the character's own left, as the template's +X).
    """
    op = find_opener(rig) if opener is None else opener
    d = _control_motion(rig, op)
    mag = np.linalg.norm(d, axis=1)
    top = mag.max()
    if top <= 0:
        raise CharacterFitError(f"'{rig.control_names[op]}' moves nothing, so it cannot open the mouth")
    moved = mag / top
    low_idx = np.nonzero(moved > 0.35)[0]
    up_idx = np.nonzero(moved < 0.15)[0]
    if not len(low_idx) or not len(up_idx):
        raise CharacterFitError("could not find the lips: the jaw opener moves the whole head alike; "
                                "set the lip landmarks by hand (select vertices, Set Landmark)")
    b = rig.basis
    # nearest resting (upper) vertex for every moving (lower) vertex, in blocks to bound memory
    near, dist = np.empty(len(low_idx), np.int64), np.empty(len(low_idx))
    for lo in range(0, len(low_idx), 512):
        chunk = low_idx[lo:lo + 512]
        dd = np.linalg.norm(b[chunk, None] - b[None, up_idx], axis=-1)
        j = dd.argmin(1)
        near[lo:lo + 512], dist[lo:lo + 512] = up_idx[j], dd[np.arange(len(chunk)), j]
    sep = np.linalg.norm(d[low_idx] - d[near], axis=1)
    # how sharply the opener tears the surface there: relative motion over rest distance, both
    # scale-free (motion over the largest motion, distance over the moving region's size), so a
    # small and a large opening, or a jaw bone and its baked shape key, find the same line
    size = float(np.ptp(b[low_idx], axis=0).max()) or 1.0
    tear = (sep / top) / (dist / size + 0.004)
    keep = tear >= 0.3 * tear.max()
    lower, upper = low_idx[keep], near[keep]
    mid = 0.5 * (b[lower] + b[upper])
    w = tear[keep]
    down = (d[lower] * w[:, None]).sum(0)
    up = -down / np.linalg.norm(down)
    centre_pt = (mid * w[:, None]).sum(0) / w.sum()
    fwd = centre_pt - b.mean(0)
    fwd -= up * (fwd @ up)
    fwd /= np.linalg.norm(fwd)
    left = np.cross(up, fwd)
    x = (mid - centre_pt) @ left
    if np.ptp(x) <= 0:
        raise CharacterFitError("could not find the mouth corners: the lips tear apart at one point only; "
                                "set the corner landmarks by hand")
    found = {}
    # corners: extreme torn pairs along the mouth line; a corner is where the lips join, their mean
    i_l, i_r = int(np.argmax(x)), int(np.argmin(x))
    found["lip_corner_left"] = np.array(sorted({int(lower[i_l]), int(upper[i_l])}))
    found["lip_corner_right"] = np.array(sorted({int(lower[i_r]), int(upper[i_r])}))
    c = 0.5 * (x[i_l] + x[i_r])
    off_mid = np.abs(x - c)
    near_mid = off_mid <= off_mid.min() + 0.01 * (x[i_l] - x[i_r])  # the pairs on the mid-line; the sharpest
    i_c = int(np.argmax(np.where(near_mid, w, -np.inf)))
    found["lip_upper_center"] = np.array([int(upper[i_c])])
    found["lip_lower_center"] = np.array([int(lower[i_c])])
    # chin: the vertex the opener moves most near the mouth's mid-plane, below and not behind the lips
    width = x[i_l] - x[i_r]
    rel = b - centre_pt
    cand = np.nonzero((np.abs(rel @ left - c) < 0.1 * width) & (moved > 0.5) & (rel @ fwd > -0.6 * width)
                      & (rel @ up < -0.5 * width))[0]
    if not len(cand):
        cand = np.nonzero(moved > 0.5)[0]
    found["chin"] = np.array([int(cand[np.argmax(moved[cand] - 1e-3 * (rel[cand] @ up) / width)])])
    src = {n: "detected" for n in found}
    lm = Landmarks(found, src, op)
    return derive_between(rig, lm)


def derive_between(rig: RigModel, lm: Landmarks) -> Landmarks:
    """Points halfway between the lip centres and the corners, on each lip (from the opener's tear).

    Upper points: vertices the opener leaves at rest; lower: vertices it moves; the one nearest
    the halfway point of centre and corner on that lip.
    """
    d = _control_motion(rig, lm.opener)
    moved = np.linalg.norm(d, axis=1)
    moved = moved / max(moved.max(), 1e-30)
    b = rig.basis
    out = dict(lm.vertices)
    src = dict(lm.source)
    pos = {n: b[lm.vertices[n]].mean(0) for n in USER_LANDMARKS}
    for lip, centre, mask in (("upper", "lip_upper_center", moved < 0.5), ("lower", "lip_lower_center", moved >= 0.5)):
        for side in ("left", "right"):
            name = f"lip_{lip}_{side}"
            if src.get(name) == "user":
                continue
            target = 0.5 * (pos[centre] + pos[f"lip_corner_{side}"])
            cand = np.nonzero(mask)[0]
            out[name] = np.array([int(cand[np.argmin(np.linalg.norm(b[cand] - target, axis=1))])])
            src[name] = "derived"
    return Landmarks(out, src, lm.opener)


# ------------------------------------------------------------------------------ mouth frame and features

@dataclass
class MouthFrame:
    """Origin between the lip centres; rows of `axes`: left, up, forward; unit = mouth width."""

    origin: np.ndarray
    axes: np.ndarray
    scale: float

    def to_local(self, pts: np.ndarray) -> np.ndarray:
        return (np.asarray(pts) - self.origin) @ self.axes.T / self.scale


def mouth_frame(rig: RigModel, lm: Landmarks) -> MouthFrame:
    """The rest mouth frame of a head: left along the corners, up against the jaw's opening motion."""
    p = dict(zip(LANDMARKS, lm.points(rig.basis)))
    origin = 0.5 * (p["lip_upper_center"] + p["lip_lower_center"])
    left = p["lip_corner_left"] - p["lip_corner_right"]
    width = float(np.linalg.norm(left))
    if width <= 0:
        raise CharacterFitError("the two mouth corner landmarks are at the same place: set them on the "
                                "left and right corners of the mouth")
    left /= width
    # forward: a face is curved, so the lip centres stand in front of the corners
    fwd = origin - 0.5 * (p["lip_corner_left"] + p["lip_corner_right"])
    fwd -= left * (fwd @ left)
    down = _control_motion(rig, lm.opener)[lm.vertices["lip_lower_center"]].mean(0)
    down -= left * (down @ left)
    if np.linalg.norm(down) <= 1e-9 * width:
        raise CharacterFitError(f"'{rig.control_names[lm.opener]}' does not move the lower lip centre: "
                                "check the lip landmarks")
    if np.linalg.norm(fwd) < 0.03 * width:  # a flat mouth: fall back to the jaw's opening motion for up
        up = -down / np.linalg.norm(down)
        fwd = np.cross(left, up)
    else:
        fwd /= np.linalg.norm(fwd)
        up = np.cross(fwd, left)
        if up @ down > 0:
            raise CharacterFitError("the jaw opener closes the mouth upward, or the corner landmarks are swapped: "
                                    "check lip_corner_left is on the character's left")
    return MouthFrame(origin, np.stack([left, up, fwd]), width)


def lip_gaps(points: np.ndarray, frame: MouthFrame) -> np.ndarray:
    """(..., len(GAP_PAIRS)) signed inner-lip gaps along the frame's up axis, in mouth widths
    (negative = the lips cross)."""
    idx = {n: i for i, n in enumerate(LANDMARKS)}
    return np.stack([(points[..., idx[u], :] - points[..., idx[lo], :]) @ frame.axes[1] / frame.scale
                     for u, lo in GAP_PAIRS], -1)


def features(points: np.ndarray, rest: np.ndarray, frame: MouthFrame) -> np.ndarray:
    """(N, 3L + gaps) carrier: landmark offsets from rest in the mouth frame, then absolute lip gaps.

    Both are in mouth widths, so the same numbers mean the same mouth on any head.
    """
    pts = np.asarray(points, np.float64)
    off = (pts - rest) @ frame.axes.T / frame.scale
    return np.concatenate([off.reshape(len(pts), -1), lip_gaps(pts, frame)], 1)


def feature_weights() -> np.ndarray:
    return np.concatenate([np.ones(3 * len(LANDMARKS)), np.asarray(GAP_WEIGHT)])


# ------------------------------------------------------------------------------ the template's side

def template_rig() -> RigModel:
    """The template head as a RigModel: its shape keys, and the jaw bone (value = angle in radians)."""
    from ..head.channels import FACE_SHAPE_KEYS, JAW_MAX_ANGLE
    from ..head.template_head import template_head
    h = template_head()
    return RigModel(h.face_basis, h.face_deltas, list(FACE_SHAPE_KEYS), np.tile([0.0, 1.0], (len(FACE_SHAPE_KEYS), 1)),
                    ["jaw"], h.jaw_pivot[None], h.jaw_axis[None], h.jaw_weights[:, None], [[0.0, JAW_MAX_ANGLE]])


def template_controls(face_values: np.ndarray) -> np.ndarray:
    """Template rig channel values (FACE_CHANNELS order) -> `template_rig()` control values."""
    from ..head.channels import FACE_CHANNELS, FACE_SHAPE_KEYS, JAW_CHANNEL, JAW_MAX_ANGLE
    v = np.atleast_2d(np.asarray(face_values, np.float64))
    keys = v[:, [FACE_CHANNELS.index(k) for k in FACE_SHAPE_KEYS]]
    return np.concatenate([keys, v[:, [FACE_CHANNELS.index(JAW_CHANNEL)]] * JAW_MAX_ANGLE], 1)


@dataclass
class TemplateCarrier:
    """The template's landmarks, frame and rest landmark positions (computed once per process)."""

    rig: RigModel          # restricted to the landmark vertices
    landmarks: Landmarks   # indices into `rig`'s vertices
    frame: MouthFrame
    rest: np.ndarray       # (L, 3)

    def features(self, face_values: np.ndarray) -> np.ndarray:
        pts = self.landmarks.points(self.rig.evaluate(template_controls(face_values)))
        return features(pts, self.rest, self.frame)

    def gap_m(self, face_values: np.ndarray) -> np.ndarray:
        """Centre inner-lip gap of the template head in metres per frame."""
        pts = self.landmarks.points(self.rig.evaluate(template_controls(face_values)))
        return lip_gaps(pts, self.frame)[:, 0] * self.frame.scale * self.rig.unit_m


_TEMPLATE: TemplateCarrier | None = None


def template_carrier() -> TemplateCarrier:
    """Template landmarks: detected as on any head, with the lip centres its vertex groups name."""
    global _TEMPLATE
    if _TEMPLATE is None:
        from ..head.template_head import template_head
        full = template_rig()
        lm = detect_landmarks(full)
        groups = template_head().vertex_groups
        verts = dict(lm.vertices, lip_upper_center=np.asarray(groups["lip_upper_center"]),
                     lip_lower_center=np.asarray(groups["lip_lower_center"]))
        lm = derive_between(full, Landmarks(verts, dict(lm.source, lip_upper_center="user", lip_lower_center="user"),
                                            lm.opener))
        sub, local = restrict(full, lm)
        frame = mouth_frame(full, lm)
        _TEMPLATE = TemplateCarrier(sub, local, frame, local.points(sub.basis))
    return _TEMPLATE


def restrict(rig: RigModel, lm: Landmarks) -> tuple[RigModel, Landmarks]:
    """The rig on the landmark vertices only, and the landmarks re-indexed into that subset."""
    used = np.unique(np.concatenate([lm.vertices[n] for n in LANDMARKS]))
    pos = {int(v): i for i, v in enumerate(used)}
    local = {n: np.array([pos[int(v)] for v in lm.vertices[n]]) for n in LANDMARKS}
    return rig.subset(used), Landmarks(local, dict(lm.source), lm.opener)


# ------------------------------------------------------------------------------ sampling the character's rig

def mouth_controls(rig: RigModel, lm: Landmarks, frame: MouthFrame) -> np.ndarray:
    """Indices of the controls that move any landmark by MOUTH_MOTION mouth widths (eyes, brows drop out)."""
    sub, local = restrict(rig, lm)
    out = []
    for c in range(rig.n_controls):
        lo, hi = rig.ranges[c]
        v = np.zeros((2, rig.n_controls))
        v[0, c], v[1, c] = lo, hi
        pts = local.points(sub.evaluate(v))
        rest = local.points(sub.basis)
        if np.linalg.norm(pts - rest, axis=-1).max() / frame.scale >= MOUTH_MOTION:
            out.append(c)
    return np.array(out, np.int64)


def sample_controls(rig: RigModel, n: int, rng: np.random.Generator, opener: int, active: float = 2.5) -> np.ndarray:
    """Sparse random control vectors, biased to the jaw: a few controls at once, mostly mouth shapes.

    Each row draws 1 + Poisson(active) controls at random values in their ranges; 60% of rows
    also open the jaw. Near-closed lips come from `close_some`.
    """
    ranges = rig.ranges
    c = rig.n_controls
    vals = np.zeros((n, c))
    k = 1 + rng.poisson(active, n)
    for i in range(n):
        pick = rng.choice(c, size=min(int(k[i]), c), replace=False)
        vals[i, pick] = rng.uniform(0, 1, len(pick)) ** 1.5
    jaw = rng.uniform(0, 1, n) < 0.6
    vals[jaw, opener] = rng.uniform(0, 1, jaw.sum())
    lo, hi = ranges[:, 0], ranges[:, 1]
    span = np.where(np.abs(hi) >= np.abs(lo), hi, lo)  # draw from rest (0 where in range) toward the far end
    base = np.clip(0.0, lo, hi)
    return base + vals * (span - base)


def close_some(rig: RigModel, lm: Landmarks, frame: MouthFrame, vals: np.ndarray, rng: np.random.Generator,
               share: float = 0.4) -> np.ndarray:
    """Set, in `share` of the rows, the shape key that best closes the lips to the value that seals them.

    Sealed lips are a small set in a random draw but decide every /p b m/, so they are made on
    purpose: for each row the key whose change brings the centre gap to zero with the smallest
    step (the gap is linear in a shape key for fixed others) is set to that value times U(0.9, 1.05).
    """
    sub, local = restrict(rig, lm)
    out = vals.copy()
    rows = np.nonzero(rng.uniform(0, 1, len(vals)) < share)[0]
    nk = len(rig.key_names)
    if not len(rows) or not nk:
        return out
    ranges = rig.ranges[:nk]
    g0 = lip_gaps(local.points(sub.evaluate(out[rows])), frame)[:, 0]
    # d gap / d key: exact for shape keys (they are linear); bones left as drawn
    slope = lip_gaps(local.points(sub.evaluate(np.eye(sub.n_controls)[:nk])), frame)[:, 0] \
        - lip_gaps(local.points(sub.basis[None]), frame)[0, 0]
    # with bones present the slope of a key is the same only where bones are at rest: good enough for sampling
    with np.errstate(divide="ignore", invalid="ignore"):
        target = out[rows, :nk] - g0[:, None] / np.where(np.abs(slope) > 1e-9, slope, np.nan)[None]
    ok = np.isfinite(target) & (target >= ranges[:, 0]) & (target <= ranges[:, 1]) & (g0[:, None] > 0)
    step = np.where(ok, np.abs(target - out[rows, :nk]), np.inf)
    j = step.argmin(1)
    has = np.isfinite(step[np.arange(len(rows)), j])
    r, j = rows[has], j[has]
    out[r, j] = np.clip(target[has, j] * rng.uniform(0.9, 1.05, len(r)), ranges[j, 0], ranges[j, 1])
    return out


def orient_opener(sub: RigModel, lm: Landmarks, frame: MouthFrame) -> RigModel:
    """A bone that opens the jaw turns one way only: keep the half of its range that parts the lips."""
    nk = len(sub.key_names)
    j = lm.opener - nk
    if j < 0:
        return sub
    lo, hi = sub.bone_range[j]
    probe = np.zeros((2, sub.n_controls))
    probe[0, lm.opener], probe[1, lm.opener] = lo, hi
    g = lip_gaps(lm.points(sub.evaluate(probe)), frame)[:, 0]
    rng_ = sub.bone_range.copy()
    rng_[j] = [0.0, hi] if g[1] >= g[0] else [lo, 0.0]
    return replace(sub, bone_range=rng_)


def _check_expressive(sub: RigModel, lm: Landmarks, frame: MouthFrame) -> None:
    """A rig that cannot part the lips by 10% of the mouth width, or close them again, is refused."""
    n = sub.n_controls
    v = np.zeros((1, n))
    lo, hi = sub.ranges[lm.opener]
    v[0, lm.opener] = hi if abs(hi) >= abs(lo) else lo
    g_open = lip_gaps(lm.points(sub.evaluate(v)), frame)[0, 0]
    g_rest = lip_gaps(lm.points(sub.basis[None]), frame)[0, 0]
    if g_open - g_rest < 0.1:
        raise CharacterFitError(f"the rig cannot open the mouth: its strongest jaw control "
                                f"'{sub.control_names[lm.opener].split(':', 1)[1]}' parts the lip landmarks by only "
                                f"{100 * (g_open - g_rest):.0f}% of the mouth width. Add a jawOpen shape key or a jaw "
                                f"bone (or check the lip landmarks)")


def speechlike_template_values(rng: np.random.Generator, n: int) -> np.ndarray:
    """Template rig frames of the kinds speech makes: jaw openings, seals (mouthClose = 2 x jaw), smiles, puckers."""
    from ..head.channels import CLOSE, FACE_CHANNELS, JAW
    from ..head.template_head import seal_to_mouth_close
    v = np.zeros((n, len(FACE_CHANNELS)))
    v[:, JAW] = rng.uniform(0, 0.7, n)
    for name in ("mouthFunnel", "mouthPucker", "mouthSmileLeft", "mouthSmileRight", "mouthStretchLeft",
                 "mouthStretchRight", "mouthRollLower", "mouthLowerDownLeft", "mouthLowerDownRight",
                 "mouthUpperUpLeft", "mouthUpperUpRight"):
        on = rng.uniform(0, 1, n) < 0.2
        v[on, FACE_CHANNELS.index(name)] = rng.uniform(0, 0.7, on.sum())
    seal = rng.uniform(0, 1, n) < 0.3
    v[:, CLOSE] = seal_to_mouth_close(seal.astype(float), v[:, JAW])
    return np.clip(v, 0.0, 1.0)  # as inference clamps its output


# ------------------------------------------------------------------------------ per-frame bounded least squares

def solve_controls(rig: RigModel, lm: Landmarks, frame: MouthFrame, rest: np.ndarray, target: np.ndarray,
                   init: np.ndarray, prior: float = 5e-5, iters: int = 60, outer: int | None = None) -> np.ndarray:
    """Controls within their ranges whose landmark features best match `target`, per frame.

    Minimizes |W (f(c) - target)|^2 + prior |(c - init) / span|^2 subject to the ranges: the
    Mesh2Rig's answer `init` picks the mix, this makes the lip gaps (weighted GAP_WEIGHT) exact.
    Shape keys are linear, so f is linear in them and one Gauss-Newton step with an exact
    box-constrained solve (`_box_qp`) suffices; bones turn, so a rig with bones re-linearizes
    (`outer` times, default 3). Jacobians by finite differences on the numpy rig.
    """
    x = np.array(init, np.float64)
    n, c = x.shape
    if not n:
        return x
    lo, hi = rig.ranges[:, 0], rig.ranges[:, 1]
    span = np.maximum(hi - lo, 1e-9)
    w = feature_weights()
    has_bones = len(rig.bone_names) > 0
    n_outer = (3 if has_bones else 1) if outer is None else outer

    def feats(v):
        return features(lm.points(rig.evaluate(v)), rest, frame)

    eps = 1e-3 * span
    for _ in range(n_outer):
        f0 = feats(x)
        if has_bones:  # per-frame Jacobian (N, F, C)
            probe = np.repeat(x[:, None], c, 1) + np.diag(eps)[None]
            jac = (feats(probe.reshape(-1, c)).reshape(n, c, -1) - f0[:, None]) / eps[None, :, None]
            jac = jac.transpose(0, 2, 1)
        else:  # linear: one Jacobian for every frame
            base = feats(np.zeros((1, c)))
            jac = ((feats(np.diag(eps)) - base) / eps[:, None]).T[None]
        jw = jac * w[None, :, None]
        hess = np.einsum("nfc,nfd->ncd", jw, jac) + np.diag(prior / span ** 2)[None]
        g0 = np.einsum("nfc,nf->nc", jw, f0 - target) + prior * (x - init) / span ** 2   # gradient at d = 0
        d = _box_qp(np.broadcast_to(hess, (n, c, c)), g0, lo - x, hi - x, iters)
        x = np.clip(x + d, lo, hi)
    return x


def _box_qp(hess: np.ndarray, grad: np.ndarray, lo: np.ndarray, hi: np.ndarray, iters: int = 100) -> np.ndarray:
    """argmin_d 0.5 d'Hd + g'd subject to lo <= d <= hi, for every frame at once (H: (N, C, C)).

    An active-set (projected Newton) method: solve for the free controls with the others held at
    their bounds, bind the worst one that leaves the box, free the bound ones whose gradient
    points inward, repeat on the frames not settled yet. Exact (to rounding) where it settles; the
    lip-gap weight makes H ill-conditioned, which first-order methods crawl through and this does not.
    A frame that does not settle keeps its start (d = 0) if that is better.
    """
    n, c = grad.shape
    at_lo = np.zeros((n, c), bool)  # (a warm start from the gradient's signs settled fewer frames: measured)
    at_hi = np.zeros((n, c), bool)
    d = np.zeros_like(grad)
    todo = np.arange(n)
    eye = np.eye(c)[None]
    for _ in range(max(1, min(iters, 4 * c))):
        h, g, l_, u_ = hess[todo], grad[todo], lo[todo], hi[todo]
        al, ah = at_lo[todo], at_hi[todo]
        free = ~(al | ah)
        fixed = np.where(al, l_, np.where(ah, u_, 0.0))
        a = np.where(free[:, :, None] & free[:, None, :], h, eye)
        rhs = np.where(free, -g - np.einsum("ncd,nd->nc", h, fixed), fixed)
        sol = np.linalg.solve(a, rhs[..., None])[..., 0]
        viol = np.where(free, np.maximum(l_ - sol, 0.0) + np.maximum(sol - u_, 0.0), 0.0)
        dd = np.clip(sol, l_, u_)
        g_now = g + np.einsum("ncd,nd->nc", h, dd)
        release = (al & (g_now < -1e-12)) | (ah & (g_now > 1e-12))
        d[todo] = dd
        bind = viol.max(1) > 1e-12
        worst = viol.argmax(1)
        r = np.nonzero(bind)[0]
        al[r, worst[r]] |= sol[r, worst[r]] < l_[r, worst[r]]
        ah[r, worst[r]] |= sol[r, worst[r]] > u_[r, worst[r]]
        rel = release & ~bind[:, None]  # a frame binds first, releases once it has nothing to bind
        al &= ~rel
        ah &= ~rel
        at_lo[todo], at_hi[todo] = al, ah
        todo = todo[bind | rel.any(1)]
        if not len(todo):
            break
    q = 0.5 * np.einsum("nc,ncd,nd->n", d, hess, d) + (grad * d).sum(1)
    return np.where((q <= 0)[:, None], d, 0.0)  # never worse than where it started (the Mesh2Rig's answer)
