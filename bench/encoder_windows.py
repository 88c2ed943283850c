"""What a speech-encoder window costs, and how far its frames move with the window around them.

    OMP_NUM_THREADS=1 .venv/bin/python bench/encoder_windows.py [--encoder whisper-base] [--repeats 3]

Whisper's encoder attends over its whole window, so a line's frames depend on what else the window
holds. Two questions decide how `core/runtime/speech_encoder.py` windows audio:
- a short line: does a window as long as the line give the frames a 30 s window (the line, then
  silence) gives? And what does each cost?
- a batch of short lines: does packing several lines into one 30 s window (the way Whisper is fed)
  cost less CPU per audio second than one short window a line, and does it keep their frames?
- a long line (the lines back to back): what do its pieces cut at the pauses (`speech_encoder.pieces`)
  cost, against 10 s windows overlapping by 3 s (each frame kept from the window where it sits furthest
  from an edge: the scheme before pieces)?
Prints CPU seconds per audio second (process time, one thread) and the relative difference
|a - b| / |b| of the lines' frames against each line encoded alone in its own short window.
Audio: the real English dev clips (bench/eval_sets.py "real").
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from voice2face.bench import eval_sets
from voice2face.core.runtime import speech_encoder as se


def _encode_mel(model, mel: np.ndarray, length: int, floor: float) -> tuple[np.ndarray, float]:
    import ctranslate2
    window = np.full((1, se.N_MELS, length), floor, np.float32)
    window[0, :, :mel.shape[1]] = mel[:, :length]
    t0 = time.process_time()
    out = np.asarray(model.encode(ctranslate2.StorageView.from_array(window)))[0]
    return out, time.process_time() - t0


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--encoder", default=se.DEFAULT_ENCODER, choices=tuple(se.ENCODERS))
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    model = se.load_encoder(args.encoder, 1)
    lead = np.zeros(se.lead_frames() * se.HOP, np.float32)
    lines = [it.samples for it in eval_sets.load("real")]
    audio_s = sum(len(x) for x in lines) / 16000
    _encode_mel(model, se.log_mel(np.concatenate([lead, lines[0], lead])), 3000, -1.0)  # warm-up

    alone, cost_alone, cost_30 = [], 0.0, 0.0
    rel_30 = []
    for x in lines:
        mel = se.log_mel(np.concatenate([lead, x, lead]))
        n = mel.shape[1] - mel.shape[1] % 2
        length = min(se.MAX_WINDOW, int(np.ceil(n / 100) * 100))
        best_short, best_30 = np.inf, np.inf
        for _ in range(args.repeats):
            short, c_short = _encode_mel(model, mel, length, mel.min())
            full, c_30 = _encode_mel(model, mel, 3000, mel.min())
            best_short, best_30 = min(best_short, c_short), min(best_30, c_30)
        alone.append(short[:n // 2])
        rel_30.append(_rel(short[:n // 2], full[:n // 2]))
        cost_alone += best_short
        cost_30 += best_30
    print(f"{len(lines)} real English lines, {audio_s:.1f} s of audio, {args.encoder}, 1 thread")
    print(f"{'window':40s} {'CPU s / audio s':>16s} {'frames vs own window':>22s}")
    print(f"{'one window a line, as long as the line':40s} {cost_alone / audio_s:16.4f} {0.0:22.3f}")
    print(f"{'one 30 s window a line (line + silence)':40s} {cost_30 / audio_s:16.4f} "
          f"{float(np.median(rel_30)):22.3f}  (median over lines)")

    # packed: lines back to back (each with its silence lead) in 30 s windows
    packed_cost, rel_packed, i = 0.0, [], 0
    while i < len(lines):
        parts, spans, used = [], [], 0
        while i < len(lines):
            piece = np.concatenate([lead, lines[i], lead])
            m = len(piece) // se.MEL_HOP
            m -= m % 2
            if used + m > 3000 and parts:
                break
            parts.append(piece[:m * se.MEL_HOP])
            spans.append((used // 2, (used + m) // 2, i))
            used += m
            i += 1
        mel = se.log_mel(np.concatenate(parts))
        best = np.inf
        for _ in range(args.repeats):
            out, c = _encode_mel(model, mel, 3000, mel.min())
            best = min(best, c)
        packed_cost += best
        for a, b, k in spans:
            n = min(b - a, len(alone[k]))
            rel_packed.append(_rel(out[a:a + n], alone[k][:n]))
    print(f"{'lines packed into shared 30 s windows':40s} {packed_cost / audio_s:16.4f} "
          f"{float(np.median(rel_packed)):22.3f}  (median over lines)")

    long = np.concatenate(lines)
    piece_cost = 0.0
    for a, b in se.pieces(long):
        mel = se.log_mel(np.concatenate([lead, long[a:b], lead]))
        n = mel.shape[1] - mel.shape[1] % 2
        piece_cost += min(_encode_mel(model, mel, int(np.ceil(n / 100) * 100), mel.min())[1] for _ in range(args.repeats))
    mel = se.log_mel(np.concatenate([lead, long, lead]))
    overlap_cost, n_windows = 0.0, 0
    for start in range(0, mel.shape[1] - 300, 700):  # 10 s windows, 7 s apart
        part = mel[:, start:start + se.MAX_WINDOW]
        overlap_cost += min(_encode_mel(model, part, se.MAX_WINDOW, mel.min())[1] for _ in range(args.repeats))
        n_windows += 1
    long_s = len(long) / 16000
    print(f"one long line, the lines back to back ({long_s:.1f} s):")
    print(f"{'  pieces cut at its pauses':40s} {piece_cost / long_s:16.4f}  ({len(se.pieces(long))} windows)")
    print(f"{'  10 s windows overlapping by 3 s':40s} {overlap_cost / long_s:16.4f}  ({n_windows} windows)")


if __name__ == "__main__":
    main()
