"""espeak-ng speech with exact phone timings, through libespeak-ng's C API (ctypes).

espeak-ng synthesizes synchronously (AUDIO_OUTPUT_SYNCHRONOUS) and hands every audio chunk to a
callback together with its events; espeakEVENT_PHONEME events carry the phoneme mnemonic in
`id.string` and the sample index where the phoneme starts. A phone segment runs from its event to
the next one.

The library keeps global state, so each corpus batch runs in its own process:

    python -m voice2face.core.corpus.espeak JOBS.json OUTDIR

reads [{"uid", "text", "voice", "rate", "pitch", "range"}], writes OUTDIR/<uid>.wav (22.05 kHz) and
OUTDIR/<uid>.json ({"sr", "n_samples", "events": [[sample, mnemonic], ...]}).

Mapping to the project's phones (`to_phones`): an explicit table for espeak's common mnemonics
(English, German, Spanish, French, Dutch, Italian, Portuguese), then the mnemonic without its
modifiers (`:` length, `;` palatalized, `~` nasal, `#` `-` `^` `/` variants), then its first
character; anything else becomes the neutral vowel (counted in `unknown_phones`).
Affricates expand to two phones (pf -> p f, ts -> t s). Pauses ("_", "_:", "_!", ...) are "pau".

espeak-ng marks a stop at its burst: the silent closure before the burst is reported as the end of
the preceding phone (or pause). `move_stop_closures` finds that low-energy run in the audio and
moves it onto the stop, so /p b/ segments contain the lips' closure.
"""
from __future__ import annotations

import ctypes
import json
import sys
from pathlib import Path

import numpy as np

from ..runtime.phones import normalize

AUDIO_OUTPUT_SYNCHRONOUS = 2
INITIALIZE_PHONEME_EVENTS = 0x0001
INITIALIZE_DONT_EXIT = 0x8000
EVENT_LIST_TERMINATED = 0
EVENT_PHONEME = 7
POS_CHARACTER = 1
CHARS_UTF8 = 1
PARAM_RATE, PARAM_VOLUME, PARAM_PITCH, PARAM_RANGE = 1, 2, 3, 4

# ---------------------------------------------------------------------------- voices and text
VARIANTS = ("m1", "m2", "m3", "m4", "m5", "m6", "m7", "f1", "f2", "f3", "f4", "f5", "klatt", "klatt2",
            "klatt3", "Andy", "Annie", "Alicia", "Denis", "Diogo", "Gene", "Henrique", "Hugo", "Lee",
            "Marco", "Mario", "Michael", "Mike", "adam", "anika", "belinda", "benjamin", "caleb", "david",
            "ed", "edward", "iven", "john", "linda", "max", "michel", "norbert", "pablo", "paul", "pedro",
            "quincy", "rob", "robert", "steph", "travis", "victor", "zac")

# small word lists (meaning is not the point: varied phones, many lip consonants)
WORDS = {
    "de": ("Bahn Baum Bild blau Brot Buch bitte Papa Mama Puppe Mann Maus Mond Mut Meer Milch Pferd Apfel "
           "Kopf Tropfen Pilz Post Preis Vater Wasser Wald Welt Fisch Fenster fahren finden Himmel immer "
           "schnell Schule Sonne Stadt Tisch Tür Uhr Vogel Zeit Zug zwei drei vier fünf sieben heute morgen "
           "gut schön klein groß warm kalt und aber oder mit über unter neben haben sein machen spielen "
           "lieben bauen Bäcker Brücke Möbel müde Lippe Suppe Hummel Ampel Kamm Lampe").split(),
    "es": ("padre madre bebé boca barco bien bueno blanco bonito mapa mesa mano mucho mujer mundo playa "
           "plato pan pelo perro pequeño pobre puerta pueblo pimiento fuego feliz vaso vino verde viento "
           "agua arriba abajo casa calle cielo coche comer dormir escuela hablar hombre jugar libro lluvia "
           "niño noche nube ojo queso rojo siempre sol tiempo tierra uno dos tres cuatro cinco y pero con "
           "sin para por muy ambos bomba lámpara campo sombrero").split(),
    "fr": ("papa maman bébé beau bon bien blanc bleu bouche bateau pain pomme pont porte petit peu plus "
           "plage main maison mer mère monde mouton moi fleur feu femme fille vent vert ville vin eau arbre "
           "chat chien ciel cheval enfant école heure jardin jour lune livre nuit oiseau rouge soleil table "
           "temps toujours un deux trois quatre cinq et mais avec sans pour très jambe chambre lampe "
           "pompier bonbon ombre").split(),
    "nl": ("papa mama baby boom boot brood brief blauw bal pen pop paard post appel mooi man maan melk "
           "moeder muis meer vader vis vlag fiets water wit weg week huis hond hemel hier kaas kat kind "
           "klein groot goed school straat stoel tafel tijd trein zon zee zomer een twee drie vier vijf "
           "en maar met zonder voor onder boven lamp kamp lippen zeep snoep mop").split(),
    "it": ("papà mamma bambino bello bene bianco blu bocca barca pane pesce pietra piccolo piede porta "
           "pioggia mano mare madre mela mondo molto fiore fuoco festa fratello vino vento verde vaso acqua "
           "albero casa cane cielo città donna giorno gatto libro luna notte occhio rosso sole tavola tempo "
           "uno due tre quattro cinque e ma con senza per sempre bambola campo lampada sapone").split(),
    "fi": ("isä äiti vauva pallo poika pappi puu pöytä pieni paljon mies maito meri metsä mökki muna "
           "vesi vene vihreä valo villa aamu ilta kala kissa koira kirja kuu kylä lumi leipä talo tuli "
           "tyttö sininen hyvä kaunis yksi kaksi kolme neljä viisi ja mutta kanssa ilman lamppu kuppi "
           "sammal omena lippu kampa rumpu ampiainen").split(),
    "pt": ("pai mãe bebé boca barco bem bom branco bonito mapa mesa mão muito mulher mundo praia prato pão "
           "peixe pequeno pobre porta povo fogo feliz vaso vinho verde vento água árvore casa cão céu carro "
           "comer dormir escola falar homem jogar livro chuva menino noite olho queijo sol tempo terra um "
           "dois três quatro cinco e mas com sem para sempre ambos bomba lâmpada campo chapéu").split(),
}


# Languages without a word list speak pseudo-words: syllables in the language's own spelling, read by
# espeak-ng's letter-to-sound rules, so the phones, their timing and the prosody are that language's
# (meaning is not the point). (onsets, vowels, codas); "" is an empty onset or coda.
# Never Czech or Slovak: they are kept to judge an unseen language.
SYLLABLES = {
    "pl": ("p b m w f t d n l s z k g r j ch sz cz dz ż ś pr bl mn st", "a e i o u y ą ę ó", " m n k t ł"),
    "ru": ("п б м в ф т д н л с з к г р й ш ж ч щ пр бл мн ст", "а е и о у ы я ю э", " м н к т л й"),
    "uk": ("п б м в ф т д н л с з к г р й ш ж ч пр бл мн", "а е и о у і ї є ю я", " м н к т л й"),
    "bg": ("п б м в ф т д н л с з к г р й ш ж ч пр бл мн", "а е и о у ъ я ю", " м н к т л"),
    "hr": ("p b m v f t d n l s z k g r j š ž č ć đ pr bl mn", "a e i o u", " m n k t l j"),
    "sl": ("p b m v f t d n l s z k g r j š ž č pr bl mn", "a e i o u", " m n k t l j"),
    "sv": ("p b m v f t d n l s k g r j h sk sj st pr bl", "a e i o u y å ä ö", " m n k t l r"),
    "nb": ("p b m v f t d n l s k g r j h sk st pr bl", "a e i o u y æ ø å", " m n k t l r"),
    "is": ("p b m v f t d n l s k g r j h þ st pr bl", "a e i o u y á é í ó ú æ ö", " m n k t l r ð"),
    "af": ("p b m v f t d n l s k g r j w sk st pr bl", "a e i o u ê ô ie oe", " m n k t l r"),
    "ro": ("p b m v f t d n l s z k g r ș ț pr bl", "a e i o u ă â î", " m n c t l r"),
    "ca": ("p b m v f t d n l s z c g r x ll pr bl", "a e i o u à è é ò ó", " m n c t l r"),
    "eu": ("p b m f t d n l s z k g r x tx tz ts", "a e i o u", " n k t l r z"),
    "hu": ("p b m v f t d n l s sz z k g r j cs zs ny gy ty", "a e i o u á é í ó ö ő ú ü ű", " m n k t l r"),
    "et": ("p b m v f t d n l s k g r j h", "a e i o u õ ä ö ü", " m n k t l r s"),
    "lv": ("p b m v f t d n l s z k g r j š ž č", "a e i o u ā ē ī ū", " m n k t l r s"),
    "lt": ("p b m v f t d n l s z k g r j š ž č", "a e i o u ą ę į ų ū y ė", " m n k t l r s"),
    "tr": ("p b m v f t d n l s z k g r y ş ç c h", "a e i o u ı ö ü", " m n k t l r"),
    "sq": ("p b m v f t d n l s z k g r j sh zh ç xh dh th", "a e i o u y ë", " m n k t l r"),
    "el": ("π μπ μ β φ τ ντ ν λ σ ζ κ γ ρ χ θ δ πρ", "α ε ι ο ου η ω αι", " ν ς"),
    "cy": ("p b m f ff t d n l ll s c g r rh h w th dd", "a e i o u w y", " m n c t l r"),
    "ga": ("p b m f t d n l s c g r bh mh", "a e i o u á é í ó ú", " m n c t l r"),
    "eo": ("p b m v f t d n l s z k g r j ĉ ŝ ĝ ĵ", "a e i o u", " m n k t l r j"),
    "id": ("p b m w f t d n l s k g r j c h ny ng", "a e i o u", " m n k t l r ng"),
    "ms": ("p b m w f t d n l s k g r j c h ny", "a e i o u", " m n k t l r ng"),
    "sw": ("p b m mb w f t d n nd l s z k g r j ch sh", "a e i o u", ""),
}

PSEUDO_VOICES = tuple(SYLLABLES)  # their espeak-ng voices are the language codes


def lang_of(voice: str) -> str:
    """The word-list / phone-table language of an espeak voice name ("en-us+f2" -> "en")."""
    return voice.split("+")[0].split("-")[0]


def make_text(lang: str, rng: np.random.Generator) -> str:
    """A 4-10 word 'sentence' from the language's word list (or its pseudo-words), sometimes with a comma pause."""
    n = int(rng.integers(4, 11))
    if lang in WORDS:
        words = WORDS[lang]
        picked = [words[int(rng.integers(len(words)))] for _ in range(n)]
    else:
        picked = [pseudo_word(lang, rng) for _ in range(n)]
    if n >= 6 and rng.random() < 0.5:
        k = int(rng.integers(2, n - 2))
        picked[k] += ","
    text = " ".join(picked)
    return text[0].upper() + text[1:] + ("?" if rng.random() < 0.15 else ".")


def pseudo_word(lang: str, rng: np.random.Generator) -> str:
    """1-3 syllables in the language's spelling (SYLLABLES)."""
    onsets, vowels, codas = (part.split(" ") for part in SYLLABLES[lang])
    syllables = []
    for _ in range(int(rng.integers(1, 4))):
        syl = onsets[int(rng.integers(len(onsets)))] + vowels[int(rng.integers(len(vowels)))]
        if rng.random() < 0.3:
            syl += codas[int(rng.integers(len(codas)))]
        syllables.append(syl)
    return "".join(syllables)


# ---------------------------------------------------------------------------- phone mapping
# espeak mnemonic -> project phone(s); explicit for the common symbols
_CONS = {
    "p": "p", "b": "b", "m": "m", "f": "f", "v": "v", "t": "t", "d": "d", "n": "n", "l": "l", "s": "s",
    "z": "z", "k": "k", "g": "g", "T": "th", "D": "dh", "S": "sh", "Z": "zh", "tS": "ch", "dZ": "jh",
    "r": "r", "w": "w", "j": "y", "h": "hh", "N": "ng", "r-": "r", "R": "r", "R2": "r", "*": "d",
    "t#": "d", "d#": "d", "l/": "l", "l^": "l", "@L": "l", "L": "l", "J": "n", "n^": "n", "N^": "n",
    "x": "k", "X": "k", "C": "y", "G": "g", "Q": "g", "B": "b", "V\\": "v", "?": "hh", "H": "y",
    "pf": ("p", "f"), "pF": ("p", "f"), "ts": ("t", "s"), "dz": ("d", "z"), "tS;": "ch", "dZ;": "jh", "ss": "s", "rr": "r",
    "n-": "n", "m-": "m", "l-": "l", "r/": "r", "c": "k", "J^": "y", "z;": "z", "s;": "s", "hh": "hh",
    "w#": "w", "v#": "v", "ts;": ("t", "s"), "nn": "n", "mm": "m", "tt": "t", "pp": "p", "bb": "b",
}
_VOWELS = {
    "a": "aa", "a:": "aa", "A": "aa", "A:": "aa", "A@": "aa", "a#": "ax", "aa": "aa", "6": "ah", "6#": "ah",
    "@": "ax", "@2": "ax", "@5": "ax", "@-": "ax", "3": "er", "3:": "er", "@r": "er", "E": "eh", "E:": "eh",
    "E2": "eh", "e": "ey", "e:": "ey", "e#": "eh", "I": "ih", "I2": "ih", "I#": "ih", "i": "iy", "i:": "iy",
    "i#": "ih", "0": "ao", "O": "ao", "O:": "ao", "O@": "ao", "o@": "ao", "o": "ow", "o:": "ow", "U": "uh",
    "u": "uw", "u:": "uw", "u#": "uw", "V": "ah", "y": "uw", "y:": "uw", "Y": "uh", "Y:": "uh", "2": "uh",
    "2:": "uh", "9": "ao", "W": "uh", "aI": "ay", "aU": "aw", "eI": "ey", "OI": "oy", "oU": "ow", "@U": "ow",
    "e@": "eh", "i@": "ih", "i@3": "ih", "U@": "uh", "aI@": "ay", "aU@": "aw", "OY": "oy", "Ei": "ey",
    "9y": "uh", "Au": "aw", "au": "aw", "ai": "ay", "ei": "ey", "oi": "oy", "eu": "ey", "ui": "uw",
    "ou": "ow", "EI": "ey", "VU": "aw", "Wy": "uh", "&U~": "aw", "EU": "ey", "oI": "oy", "ia": "iy", "ie": "iy", "io": "iy", "iu": "iy", "ua": "uw", "ue": "uw", "uo": "uw",
    "a~": "aa", "E~": "eh", "O~": "ao", "W~": "uh", "e~": "ey", "o~": "ow", "u~": "uw", "i~": "iy",
    "&": "ah", "&:": "ah", "&~": "ah", "aI3": "ay", "aU3": "aw",
}
ESPEAK_PHONES: dict[str, str | tuple[str, ...]] = {**_CONS, **_VOWELS}
# per-language differences: English "a" is the TRAP vowel; the Romance r is a tongue-tip tap/trill
LANG_OVERRIDES = {
    "en": {"a": "ae"},
    "es": {"r": "l", "*": "l", "R": "l", "R2": "l", "**": "l"},
    "it": {"r": "l", "*": "l", "R": "l"},
    "pt": {"r": "l", "*": "l"},
}
_MODIFIERS = ":;~#-^/!'`,\\"
PAUSE_PREFIX = "_"


def to_phones(mnemonic: str, lang: str = "en") -> tuple[str, ...]:
    """Project phone names for one espeak mnemonic (pauses -> ("pau",))."""
    m = mnemonic.strip()
    if not m or m.startswith(PAUSE_PREFIX) or m in ("||", "|"):
        return ("pau",)
    table = {**ESPEAK_PHONES, **LANG_OVERRIDES.get(lang, {})}
    for key in (m, m.rstrip(_MODIFIERS), m.replace(":", ""), m[:2], m[:1]):
        if key in table:
            hit = table[key]
            return hit if isinstance(hit, tuple) else (hit,)
    return (normalize(m),)  # counted as unknown -> neutral vowel


def segments_from_events(events: list[tuple[int, str]], n_samples: int, sr: int, lang: str = "en",
                         lead_s: float = 0.0) -> list[tuple[float, float, str]]:
    """Phoneme events [(sample, mnemonic)] -> [(start_s, end_s, phone)] covering [0, n/sr + lead_s]:
    a leading pause of lead_s (plus anything before the first event), pauses merged, affricates split."""
    events = sorted(events, key=lambda e: e[0])
    bounds = [s for s, _ in events] + [n_samples]
    segs: list[tuple[float, float, str]] = [(0.0, lead_s + (bounds[0] / sr if events else n_samples / sr), "pau")]
    for (s, m), e in zip(events, bounds[1:]):
        if e <= s:
            continue
        if not m.strip(_MODIFIERS) and segs[-1][2] != "pau":  # a bare modifier (";", "!"): part of the phone before
            segs[-1] = (segs[-1][0], lead_s + e / sr, segs[-1][2])
            continue
        t0, t1 = lead_s + s / sr, lead_s + e / sr
        phones = to_phones(m, lang)
        # an affricate: the closure part gets 40 % of the duration
        cuts = [t0] + ([t0 + 0.4 * (t1 - t0)] if len(phones) == 2 else []) + [t1]
        for p, a, b in zip(phones, cuts[:-1], cuts[1:]):
            segs.append((max(a, segs[-1][1]), b, p))
    out: list[tuple[float, float, str]] = []
    for s, e, p in segs:
        if e <= s:
            continue
        if out and p == "pau" and out[-1][2] == "pau":
            out[-1] = (out[-1][0], e, "pau")
        else:
            out.append((s, e, p))
    return out


# ---------------------------------------------------------------------------- stop closures
STOPS = frozenset({"p", "b", "t", "d", "k", "g", "ch", "jh"})


def frame_energy_db(audio: np.ndarray, sr: int, hop_s: float = 0.0025, win_s: float = 0.005) -> np.ndarray:
    """dB energy of windows starting every hop_s (frame j covers [j*hop, j*hop + win))."""
    x = np.asarray(audio, np.float64)
    hop, win = max(1, int(hop_s * sr)), max(1, int(win_s * sr))
    csum = np.concatenate([[0.0], np.cumsum(x * x)])
    lo = np.arange(0, max(len(x) - win, 0) + 1, hop)
    return 10 * np.log10((csum[lo + win] - csum[lo]) / win + 1e-12)


def move_stop_closures(audio: np.ndarray, sr: int, segs: list[tuple[float, float, str]],
                       stops: frozenset[str] = STOPS, max_s: float = 0.12, max_after_pause_s: float = 0.08,
                       min_prev_s: float = 0.02, quiet_db: float = 25.0, hop_s: float = 0.0025
                       ) -> list[tuple[float, float, str]]:
    """Move a stop's closure from the preceding segment onto the stop.

    The closure is the quiet run that ends at (or up to 10 ms before) the stop's event: frames at
    least quiet_db under the utterance's loud frames (95th percentile of 5 ms windows). Voiced closures that espeak already puts inside the
    stop (a voice bar) are not quiet enough to move. The stop starts where the run starts, at most
    max_s (max_after_pause_s after a pause) early, leaving a preceding phone at least min_prev_s."""
    e = frame_energy_db(audio, sr, hop_s, 2 * hop_s)
    if not len(e):
        return list(segs)
    loud = np.percentile(e, 95)
    out = list(segs)
    for i in range(1, len(out)):
        s, end, p = out[i]
        if p not in stops:
            continue
        ps, _, pp = out[i - 1]
        j = min(int(round(s / hop_s)) - 2, len(e) - 1)  # the window that ends at the event
        first = max(j - int(round(max_s / hop_s)), 0)
        if j - first < 4:
            continue
        thr = loud - quiet_db
        near = [k for k in range(j, max(j - 4, first) - 1, -1) if e[k] < thr]
        if not near:
            continue
        k = near[0]
        while k - 1 >= first and e[k - 1] < thr:
            k -= 1
        start = k * hop_s
        if pp == "pau":
            start = max(start, s - max_after_pause_s, ps)
        else:
            start = max(start, ps + min_prev_s)
        if s - start >= 0.01:
            out[i - 1] = (ps, start, pp)
            out[i] = (start, end, p)
    return [seg for seg in out if seg[1] > seg[0]]  # a pause the closure took whole is gone


# ---------------------------------------------------------------------------- ctypes binding
class _Id(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint), ("text_position", ctypes.c_int),
                ("length", ctypes.c_int), ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
                ("user_data", ctypes.c_void_p), ("id", _Id)]


_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))


class Espeak:
    """One libespeak-ng instance (the library is process-global: make one per process)."""

    def __init__(self, lib: str = "libespeak-ng.so.1"):
        self.lib = ctypes.CDLL(lib)
        self.lib.espeak_Initialize.restype = ctypes.c_int
        self.lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        self.lib.espeak_Synth.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int,
                                          ctypes.c_uint, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p]
        self.sr = self.lib.espeak_Initialize(AUDIO_OUTPUT_SYNCHRONOUS, 0, None,
                                             INITIALIZE_PHONEME_EVENTS | INITIALIZE_DONT_EXIT)
        if self.sr <= 0:
            raise RuntimeError("espeak_Initialize failed")
        self._chunks: list[np.ndarray] = []
        self._events: list[tuple[int, str]] = []
        self._cb = _CALLBACK(self._on_synth)  # keep a reference: the library calls it later
        self.lib.espeak_SetSynthCallback(self._cb)

    def _on_synth(self, wav, n, events) -> int:
        if n > 0 and wav:
            self._chunks.append(np.ctypeslib.as_array(wav, (n,)).copy())
        i = 0
        while events[i].type != EVENT_LIST_TERMINATED:
            ev = events[i]
            if ev.type == EVENT_PHONEME:
                self._events.append((int(ev.sample), ev.id.string.decode("utf-8", "replace")))
            i += 1
        return 0

    def synth(self, text: str, voice: str, rate: int = 175, pitch: int = 50, prange: int = 50
              ) -> tuple[np.ndarray, list[tuple[int, str]]]:
        """(float32 audio at self.sr, [(start sample, phoneme mnemonic)]) for one text."""
        if self.lib.espeak_SetVoiceByName(voice.encode()) != 0:
            raise ValueError(f"espeak-ng has no voice {voice!r}")
        for param, value in ((PARAM_RATE, rate), (PARAM_PITCH, pitch), (PARAM_RANGE, prange)):
            self.lib.espeak_SetParameter(param, int(value), 0)
        self._chunks, self._events = [], []
        data = text.encode("utf-8")
        err = self.lib.espeak_Synth(data, len(data) + 1, 0, POS_CHARACTER, 0, CHARS_UTF8, None, None)
        self.lib.espeak_Synchronize()
        if err != 0:
            raise RuntimeError(f"espeak_Synth failed ({err}) for {text!r}")
        audio = np.concatenate(self._chunks) if self._chunks else np.zeros(0, np.int16)
        return (audio.astype(np.float32) / 32768.0), list(self._events)


def _worker(jobs_path: Path, out: Path) -> None:
    import soundfile as sf
    eng = Espeak()
    for job in json.loads(jobs_path.read_text()):
        try:
            audio, events = eng.synth(job["text"], job["voice"], job["rate"], job["pitch"], job["range"])
        except Exception as exc:  # one bad utterance must not lose the batch
            print(f"[espeak] {job['uid']}: {exc}", file=sys.stderr, flush=True)
            continue
        if len(audio) == 0 or not events:
            continue
        sf.write(out / f"{job['uid']}.wav", audio, eng.sr, subtype="PCM_16")
        (out / f"{job['uid']}.json").write_text(json.dumps(dict(sr=eng.sr, n_samples=len(audio), events=events)))


if __name__ == "__main__":
    _worker(Path(sys.argv[1]), Path(sys.argv[2]))
