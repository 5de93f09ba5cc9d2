"""Measurement: labelling of new subjects that come into view in any pose (issue 14: "starting from whatever pose
they stand in"). 85_02's marker set is learned on its first 2 s; test subjects are its segments rescaled
(`subject:…?scale=S&start=F`) and started from later frames, simulated through the mock on `ring` (nview, n
unknown), then labelled. Scored over the whole take against the scene's truth.

    .venv/bin/python -m bench.far_starts [--frames 240] [--seed 5] [--scales 0.85,0.9,1,1.1,1.15]
        [--starts 450,500,550] [--option KEY=VALUE ...] [--out DIR]

`--option` sets a `LabellingConfig` field for a second column (e.g. `challenge_lone=false`), so a rule's effect
is read on the same fused frames. ~5 s a case on this machine (the simulation; the recordings are kept in
`--out` and reused).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
from pathlib import Path
from typing import Any

from appliance.recording import RecordingReader
from bench.harness import mvcap_command
from fusion.labeling import Labeller, LabellingConfig, score_labels
from fusion.markerset import learn_markerset
from mvcap.options import parse_options
from mvcap.world import get_scene

CMU = Path(__file__).resolve().parent.parent / "tests" / "data" / "c3d" / "85_02.c3d"
LEARN_FRAMES = 240  # the first 2 s at 120 Hz


def _config(options: list[str]) -> LabellingConfig:
    values = parse_options(options)
    fields = {f.name for f in dataclasses.fields(LabellingConfig)}
    for key in values:
        if key not in fields:
            raise SystemExit(f"--option {key}: LabellingConfig has no field {key!r}")
    return LabellingConfig(**values)


def run(
    frames: int, seed: int, scales: list[float], starts: list[int], options: list[str], out: Path
) -> list[dict[str, Any]]:
    out.mkdir(parents=True, exist_ok=True)
    learned = get_scene(f"c3d:{CMU}")
    markerset = learn_markerset(learned.positions_mm[:LEARN_FRAMES], learned.labels, name="cmu41")
    configs = {"default": LabellingConfig(), **({"with options": _config(options)} if options else {})}
    rows = []
    for scale in scales:
        for start in starts:
            spec = f"subject:{CMU}?scale={scale}&start={start}"
            path = out / f"far_{scale}_{start}_{seed}_{frames}.mcap"
            if not path.exists():
                argv = [
                    "simulate",
                    "--scene",
                    spec,
                    "--rig",
                    "ring",
                    "--frames",
                    str(frames),
                    "--seed",
                    str(seed),
                ]
                done = subprocess.run(
                    [*mvcap_command(), *argv, "--out", str(path)], check=False, capture_output=True, text=True
                )
                if done.returncode != 0:
                    raise SystemExit(f"simulate {spec} failed: {done.stderr[-400:]}")
            fused = list(RecordingReader(path).fused())
            scene = get_scene(spec, seed)
            row: dict[str, Any] = {"scale": scale, "start": start}
            for name, config in configs.items():
                labeller = Labeller(markerset, config)
                score = score_labels([labeller.step(f) for f in fused], scene.positions_mm, scene.labels)
                row[name] = {"correct": round(score.correct, 4), "wrong": round(score.wrong, 4)}
            rows.append(row)
            cells = "  ".join(f"{n} {100 * r['correct']:6.2f} % / {100 * r['wrong']:5.2f} %" for n, r in
                              ((n, row[n]) for n in configs))  # fmt: skip
            print(f"×{scale} from frame {start}: {cells}  (correct / wrong)", flush=True)
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=240)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--scales", default="0.85,0.9,1,1.1,1.15")
    parser.add_argument("--starts", default="450,500,550")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", type=Path, default=Path("/tmp/mvcap-far-starts"))
    args = parser.parse_args()
    result = run(
        args.frames,
        args.seed,
        [float(x) for x in args.scales.split(",")],
        [int(x) for x in args.starts.split(",")],
        args.option,
        args.out,
    )
    print(json.dumps(result))
