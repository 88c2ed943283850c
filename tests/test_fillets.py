"""Fish Fillets NG's Dutch dub (core/fillets.py): the dialog scripts, the DTW labeller against known
espeak-ng timings, the labelled clips and their cache."""
import ctypes.util

import numpy as np
import pytest
from voice2face.core.corpus import acted_dutch as fillets
from voice2face.core.corpus import build as corpus

HAVE_DATA = (fillets.ROOT / "sound").is_dir() and any((fillets.ROOT / "script").glob("*/dialogs_nl.lua"))
needs_data = pytest.mark.skipif(not HAVE_DATA, reason=f"fillets-ng-data-nl is not installed ({fillets.ROOT})")
needs_espeak = pytest.mark.skipif(ctypes.util.find_library("espeak-ng") is None, reason="no libespeak-ng")

# two lines of the dub's subtitles, so the labeller check runs without the game data
TEXTS = ["Laten we ze allemaal uitroeien. Zulke misbaksels hebben niet het recht om dezelfde lucht te ademen.",
         "Ik krijg hoofdpijn van dat hoofd. Maar wat moeten wij ermee?"]


def test_parser_reads_dialog_str_after_its_id(tmp_path):
    script = tmp_path / "dialogs_nl.lua"
    script.write_text('\n-- a comment\ndialogId("a-m-x", "font_small", "Hi.")\ndialogStr("Hallo \\"jij\\" in \\/etc.")\n\n'
                      'dialogId("laser", "", "")\n\ndialogId("b-v-y", "font_big", "No.")\ndialogStr("Nee.")\n',
                      encoding="utf-8")
    assert fillets.parse_dialogs(script) == {"a-m-x": 'Hallo "jij" in /etc.', "b-v-y": "Nee."}


@needs_data
def test_scripts_hold_the_dutch_lines():
    texts = {}
    for script, level in fillets.dialog_scripts():
        texts.update({(level, k): v for k, v in fillets.parse_dialogs(script).items()})
    assert len(texts) > 1500
    assert texts[("barrel", "bar-m-no")] == "Nou ja, misschien heb je wel gelijk."
    lines, skipped = fillets.dialog_lines()
    assert len(lines) > 1500 and len({ln.uid for ln in lines}) == len(lines)
    assert {ln.speaker for ln in lines} == {"small_fish", "big_fish"}
    assert all("/cs/" not in str(ln.path) and ln.path.parent.name == "nl" for ln in lines)
    order = fillets.selection_order(lines)
    assert sorted(ln.uid for ln in order) == sorted(ln.uid for ln in lines)
    assert {ln.speaker for ln in order[:2]} == {"small_fish", "big_fish"}


def test_map_times_follows_the_path():
    n = 30
    diagonal = np.stack([np.arange(n), np.arange(n)], 1)
    t = np.array([0.0, 0.052, 0.1, 0.2, 0.29])
    np.testing.assert_allclose(fillets.map_times(t, diagonal, n * fillets.HOP), t, atol=1e-9)
    # reference frame 10 held over recording frames 10..19: what follows it moves 90 ms later
    held = np.array([(i, i) for i in range(10)] + [(10, j) for j in range(10, 20)] + [(i, i + 9) for i in range(11, n)])
    out = fillets.map_times(np.array([0.05, 0.095, 0.105, 0.2]), held, (n + 9) * fillets.HOP)
    np.testing.assert_allclose(out, [0.05, 0.095, 0.195, 0.29], atol=1e-9)
    assert np.all(np.diff(fillets.map_times(np.linspace(0, 0.4, 50), held, (n + 9) * fillets.HOP)) >= 0)


@needs_espeak
@pytest.mark.parametrize("dub", [False, True])
def test_dtw_recovers_known_espeak_timings(tmp_path, dub):
    """nl+m3 at rate 150 plays the recording (its own phone events are the truth) against the default nl
    voice at 175; in the dub's conditions (echo, no leading pause) the labeller assumes its echo.
    Measured on 40 subtitles: median 2.5 / 3.2 ms, 90th percentile 6 / 9 ms, every /p b m/ centre inside."""
    r = fillets.check_labeller(TEXTS, tmp_path, dub_conditions=dub, echo=fillets.ECHO if dub else None)
    assert r["lines"] == len(TEXTS) and r["pbm"] >= 8
    assert r["median_ms"] < 10 and r["p90_ms"] < 30
    assert r["pbm_inside"] >= 0.9


@needs_data
@needs_espeak
def test_labelled_clips_cover_the_clip_and_are_cached(tmp_path, monkeypatch):
    logged = []
    clips = fillets.labelled_clips(tmp_path, 0.1, log=logged.append)
    assert clips and sum(len(c.samples) for c in clips) / fillets.SR >= 6
    assert any("wall s per audio s" in m for m in logged)
    for c in clips:
        assert c.lang == "nl" and c.uid.startswith("fillets-") and c.speaker in ("small_fish", "big_fish") and c.text
        assert (tmp_path / f"{c.uid}.json").is_file()
        starts, ends = np.array([s for s, _, _ in c.segments]), np.array([e for _, e, _ in c.segments])
        assert starts[0] == 0.0 and ends[-1] == pytest.approx(len(c.samples) / fillets.SR)
        np.testing.assert_array_equal(starts[1:], ends[:-1])
        assert np.all(ends > starts)
        assert c.segments[0][2] == "pau" and c.segments[0][1] >= corpus.MIN_LEAD_S - 1e-9
        assert sum(p != "pau" for _, _, p in c.segments) >= 5

    def no_synthesis(*_args, **_kw):
        raise AssertionError("labelled again instead of read from the cache")

    monkeypatch.setattr(corpus, "synthesize_espeak", no_synthesis)
    again = fillets.labelled_clips(tmp_path, 0.1, log=logged.append)
    assert [(c.uid, c.segments) for c in again] == [(c.uid, c.segments) for c in clips]
    np.testing.assert_array_equal(again[0].samples, clips[0].samples)
