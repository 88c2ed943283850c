"""Lip-sync numbers of a model bundle on the held-out sets (DESIGN.md "How we measure", paper 4.2.1).

    python bench/eval_lipsync.py [--bundle DIR] [--preset neutral] [--sets tts,real,queen] [--full] [--untrained]
                                 [--lip-seals english_words] [--transcripts] [--join S] [--gain DB]

By default the TTS set is its quick fifth (every sentence once, the five flite voices taking turns:
about 4 min of audio, under 2 min on 2 cores); --full runs all 300 clips (every voice speaks every
sentence, about 20 min of audio). The other sets always run whole. `--join S` scores long lines: each
speaker's clips are joined, in order, into lines of at least S seconds (a 60 s line is what the speed
target is set on; the speech encoder cuts such audio into pieces, `speech_encoder.pieces`). `--gain DB`
scores every clip recorded DB louder or quieter: the ground truth follows loudness relative to the line's
own, so only what the model hears changes.

For each set (bench/eval_sets.py: held-out flite voices with exact timings; real read English
force-aligned by pocketsphinx; the 11 kHz cartoonish voice acting of Flight of the Amazon Queen's
characters that the corpus holds out whole, its subtitles force-aligned by pocketsphinx) prints,
pooled over all clips of the set:
  P / R / F1   frame-level bilabial closure over speech frames (lip gap < metrics.CLOSED_GAP_M;
               positives = frames inside /p b m/ segments)
  events       share of /p b m/ segments with at least one closed frame
  rest         share of frames inside long pauses with the whole rig at rest
  jitter       RMS lip-vertex acceleration of the curves / that of the ground truth (TTS only:
               aligned clips, real and queen, have no trustworthy ground-truth motion)
  gap@pbm, gap@other   median lip gap (mm) in /p b m/ frames and in the other speech frames: says
               how far from closing a row is when its F1 reads 0
for three rows: the model, the ground truth itself (performance.perform on the set's phones: an
upper-bound sanity row, below 1 because the closure rules and the metric's frame rules differ at
segment edges) and an all-zero rig (the mouth never moves: what "no lip-sync" scores).
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from voice2face.bench import eval_sets
from voice2face.core.head import channels
from voice2face.core.runtime.inference import Voice2FaceModel
from voice2face.core.runtime.lines import line_curves
from voice2face.core.runtime.lip_seals import DEFAULT_LIP_SEALS, LIP_SEALS
from voice2face.core.runtime.style import StyleChoice
from voice2face.core.runtime.transcript import TranscriptError
from voice2face.core.training import metrics
from voice2face.weights_io.presets import choose_style

ROOT = Path(__file__).resolve().parents[1]
BUNDLE_CANDIDATES = (ROOT / "weights_io" / "bundled", ROOT / "data" / "train" / "bundle")


@dataclass
class Tally:
    """Counts behind one row of a table, pooled over clips."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    events: int = 0
    hits: int = 0
    pause: int = 0
    rest: int = 0
    acc_sq: float = 0.0   # sum over clips of jitter^2 * (n_frames - 2)
    acc_n: int = 0
    gap_pbm: list = field(default_factory=list)    # lip gaps (m) of frames inside /p b m/
    gap_other: list = field(default_factory=list)  # and of the other speech frames
    f1_by_speaker: dict = field(default_factory=lambda: defaultdict(lambda: [0, 0, 0]))

    def add(self, face: np.ndarray, item: eval_sets.EvalItem, gap: np.ndarray | None = None) -> None:
        gap = metrics.lip_gap(face) if gap is None else gap
        self.add_closures(metrics.closure_scores(gap, item.phones), item.speaker)
        speech, positive = metrics.frame_labels(item.phones, len(gap))
        self.gap_pbm.append(gap[positive])
        self.gap_other.append(gap[speech & ~positive])
        pause = metrics.pause_frames(item.phones, len(face))
        self.pause += int(pause.sum())
        self.rest += int((np.abs(face[pause]).max(1) < metrics.REST_TOLERANCE).sum()) if pause.any() else 0

    def add_closures(self, sc: metrics.ClosureScores, speaker: str) -> None:
        """One clip's closure counts, pooled and per speaker."""
        self.tp, self.fp, self.fn = self.tp + sc.tp, self.fp + sc.fp, self.fn + sc.fn
        self.events += sc.n_events
        self.hits += sc.n_hits
        by = self.f1_by_speaker[speaker]
        by[0], by[1], by[2] = by[0] + sc.tp, by[1] + sc.fp, by[2] + sc.fn

    def add_jitter(self, jitter: float, n_frames: int) -> None:
        self.acc_sq += jitter ** 2 * max(0, n_frames - 2)
        self.acc_n += max(0, n_frames - 2)

    @staticmethod
    def prf(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
        p = tp / (tp + fp) if tp + fp else 0.0
        r = tp / (tp + fn) if tp + fn else 0.0
        return p, r, 2 * p * r / (p + r) if p + r else 0.0

    def jitter(self) -> float:
        return float(np.sqrt(self.acc_sq / self.acc_n)) if self.acc_n else 0.0


def find_bundle(explicit: str | None) -> Path:
    if explicit:
        return Path(explicit)
    for c in BUNDLE_CANDIDATES:
        if (c / "manifest.json").is_file():
            return c
    raise SystemExit("no model bundle found (looked in " + ", ".join(str(c) for c in BUNDLE_CANDIDATES)
                     + "); train one (./dev train) or pass --bundle DIR, or --untrained to test the bench")


def untrained_model(seed: int = 0) -> Voice2FaceModel:
    """The bundle architecture with random weights: for timing and plumbing, never for quality."""
    import torch
    from voice2face.core.head import rig, template_head
    from voice2face.core.runtime import features
    from voice2face.core.runtime.models import CVAE, CVAEConfig, FaceMesh2Rig
    from voice2face.core.runtime.tongue_mesh2rig import TongueMesh2Rig

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    d_face = rig.face_offsets(np.zeros((1, len(channels.FACE_CHANNELS)))).shape[1]
    tongue_rig = rng.uniform(0, 1, size=(200, len(channels.TONGUE_CHANNELS)))
    tongue_off = (rig.tongue_local_vertices(tongue_rig) - rig.tongue_local_vertices(tongue_rig[:1] * 0)).reshape(200, -1)
    stats = features.FeatureStats(np.zeros(features.N_FEATURES, np.float32), np.ones(features.N_FEATURES, np.float32))
    face = CVAE(CVAEConfig(out_dim=d_face))
    return Voice2FaceModel(
        face, CVAE(CVAEConfig(out_dim=tongue_off.shape[1], z_dim=4)),
        FaceMesh2Rig(d_face, len(channels.FACE_CHANNELS)), TongueMesh2Rig.fit(tongue_off, tongue_rig),
        stats, 0.01, 0.01, template_head.fingerprint(),
        {"neutral": np.zeros(face.cfg.z_dim, np.float32)}).eval()


def joined(items: list[eval_sets.EvalItem], seconds: float) -> list[eval_sets.EvalItem]:
    """Each speaker's clips back to back, in order, as lines of at least `seconds` (the last may be shorter)."""
    out, by_speaker = [], defaultdict(list)
    for it in items:
        by_speaker[it.speaker].append(it)
    for speaker, clips in by_speaker.items():
        parts: list[eval_sets.EvalItem] = []
        for i, it in enumerate(clips):
            parts.append(it)
            if sum(p.duration_s for p in parts) >= seconds or i == len(clips) - 1:
                phones, t = [], 0.0
                for p in parts:
                    phones += [(a + t, b + t, ph) for a, b, ph in p.phones]
                    t += p.duration_s
                out.append(eval_sets.EvalItem(f"{parts[0].id}+{len(parts) - 1}", np.concatenate([p.samples for p in parts]),
                                              phones, parts[0].set, speaker, " ".join(p.text for p in parts),
                                              timing=parts[0].timing))
                parts = []
    return out


def evaluate_set(model: Voice2FaceModel, style: StyleChoice, items: list[eval_sets.EvalItem],
                 lip_seals: str = DEFAULT_LIP_SEALS, transcripts: bool = False) -> tuple[dict[str, Tally], float, list[str]]:
    """Tallies for rows "model", "ground truth", "all-zero rig"; seconds spent in generate; and the clips
    whose transcript could not be used (`transcripts`: they are sealed by `lip_seals` instead)."""
    rows = {"model": Tally(), "ground truth": Tally(), "all-zero rig": Tally()}
    zero_gap = float(metrics.lip_gap(np.zeros((1, len(channels.FACE_CHANNELS))))[0])
    gen_s = 0.0
    refused = []
    n_face = len(channels.FACE_CHANNELS)
    for it in items:
        t0 = time.perf_counter()
        try:
            face = line_curves(model, it.samples, style, lip_seals, it.text if transcripts else None)[:, :n_face]
        except TranscriptError as e:
            refused.append(f"{it.id}: {e}")
            face = line_curves(model, it.samples, style, lip_seals)[:, :n_face]
        gen_s += time.perf_counter() - t0
        gt, _ = eval_sets.ground_truth(it)
        if len(face) != len(gt):
            raise RuntimeError(f"{it.id}: generate gave {len(face)} frames, the clip has {len(gt)}")
        rows["model"].add(face, it)
        rows["ground truth"].add(gt, it)
        zero = np.zeros_like(gt)
        rows["all-zero rig"].add(zero, it, np.full(len(zero), zero_gap))
        if it.timing == "exact":
            n = len(gt)
            rows["model"].add_jitter(metrics.lip_jitter(face), n)
            rows["ground truth"].add_jitter(metrics.lip_jitter(gt), n)
            rows["all-zero rig"].add_jitter(0.0, n)
    return rows, gen_s, refused


def print_table(name: str, items: list[eval_sets.EvalItem], rows: dict[str, Tally]) -> None:
    minutes = sum(i.duration_s for i in items) / 60
    speakers = sorted({i.speaker for i in items})
    timing = items[0].timing if items else "?"
    print(f"\n== {name}: {len(items)} clips, {minutes:.1f} min, {len(speakers)} speakers, phone timings {timing}, "
          f"{rows['model'].events} /p b m/, {rows['model'].pause} long-pause frames")
    with_jitter = rows["ground truth"].acc_n > 0
    print(f"{'':14s} {'P':>6s} {'R':>6s} {'F1':>6s} {'events':>7s} {'rest':>6s}" + (f" {'jitter':>7s}" if with_jitter else "")
          + f" {'gap@pbm':>8s} {'gap@other':>9s}  (median lip gap, mm; closed < {1000 * metrics.CLOSED_GAP_M:g})")
    ref = rows["ground truth"].jitter()
    for label, t in rows.items():
        p, r, f1 = t.prf(t.tp, t.fp, t.fn)
        events = t.hits / t.events if t.events else float("nan")
        rest = t.rest / t.pause if t.pause else float("nan")
        line = f"{label:14s} {p:6.3f} {r:6.3f} {f1:6.3f} {events:7.3f} {rest:6.3f}"
        if with_jitter:
            line += f" {t.jitter() / ref if ref else float('nan'):7.3f}"
        med = lambda g: 1000 * float(np.median(np.concatenate(g))) if sum(map(len, g)) else float("nan")
        print(line + f" {med(t.gap_pbm):8.2f} {med(t.gap_other):9.2f}")
    by = rows["model"].f1_by_speaker
    print("model F1 by speaker: " + ", ".join(f"{s} {Tally.prf(*by[s])[2]:.3f}" for s in speakers))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", help="model bundle folder (default: weights_io/bundled, else data/train/bundle)")
    ap.add_argument("--preset", default="neutral", help="style preset of the bundle to generate with")
    ap.add_argument("--sets", default=",".join(eval_sets.CHECK_SETS), help="comma-separated, of: " + ",".join(eval_sets.SETS))
    ap.add_argument("--full", action="store_true", help="the whole TTS set (every voice x every sentence)")
    ap.add_argument("--untrained", action="store_true", help="random weights of the bundle architecture "
                                                             "(tests the bench and its speed, not a model)")
    ap.add_argument("--lip-seals", default=DEFAULT_LIP_SEALS, choices=LIP_SEALS, help="whose /p b m/ seal the lips")
    ap.add_argument("--transcripts", action="store_true", help="seal on each clip's text, force-aligned (the "
                    "sets' own transcripts; a clip whose text cannot be used is sealed by --lip-seals)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--join", type=float, default=0.0, help="score lines of at least this many seconds, each "
                    "speaker's clips joined in order (0: every clip alone)")
    ap.add_argument("--gain", type=float, default=0.0, help="dB added to every clip's level before the model "
                    "hears it (the sets are recorded at -39 to -7 dBFS of speech)")
    args = ap.parse_args(argv)
    if args.join and args.transcripts:
        raise SystemExit("--join and --transcripts do not go together: a joined line's text is not aligned as one")
    wall = time.perf_counter()
    import torch
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.untrained:
        model, source = untrained_model(), "UNTRAINED (random weights, bundle architecture)"
    else:
        from voice2face.weights_io.bundle import load_bundle
        folder = find_bundle(args.bundle)
        model, source = load_bundle(folder), str(folder)
    if args.preset not in model.presets:
        raise SystemExit(f"preset {args.preset!r} is not in the model (it has: {', '.join(sorted(model.presets))})")
    style = choose_style(model, args.preset)
    print(f"model: {source}, preset {args.preset}, lip seals {'transcripts, else ' if args.transcripts else ''}"
          f"{args.lip_seals}, "
          f"TTS set {'full' if args.full else 'quick (--full for all)'}"
          + (f", clips joined into lines of {args.join:g} s or more" if args.join else "")
          + (f", every clip {args.gain:+g} dB" if args.gain else ""))
    gen_total, audio_total = 0.0, 0.0
    for name in [s.strip() for s in args.sets.split(",") if s.strip()]:
        t0 = time.perf_counter()
        items = eval_sets.load(name)
        if not args.full:
            items = eval_sets.quick_subset(items)
        if args.join:
            items = joined(items, args.join)
        if args.gain:
            items = [replace(it, samples=it.samples * np.float32(10 ** (args.gain / 20))) for it in items]
        load_s = time.perf_counter() - t0
        rows, gen_s, refused = evaluate_set(model, style, items, args.lip_seals, args.transcripts)
        gen_total += gen_s
        audio_total += sum(i.duration_s for i in items)
        print_table(name, items, rows)
        if refused:
            print(f"{len(refused)} clips sealed by {args.lip_seals}, their transcript refused; first: {refused[0]}")
        print(f"({name}: load {load_s:.1f} s, generate {gen_s:.1f} s, metrics "
              f"{time.perf_counter() - t0 - load_s - gen_s:.1f} s)")
    print(f"\nwall time {time.perf_counter() - wall:.1f} s; generate {gen_total:.1f} s for {audio_total / 60:.1f} min "
          f"of audio ({gen_total / max(audio_total, 1e-9):.3f} s per s), torch threads {torch.get_num_threads()}")


if __name__ == "__main__":
    main()
