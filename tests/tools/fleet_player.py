"""Plays a robot's scored drive on its router: the scorer's ``Score`` and the encoder's ``Preview`` messages.

``python tests/tools/fleet_player.py CONFIG DRIVE SECONDS [FPS]``: DRIVE is a folder made by the
fleet test from one real scoring run (``ivm``'s pipeline on a real clip): ``scores.json`` (per
frame: score, raw, rank, interesting, map) and ``<i>.jpg`` (each frame's preview).  The drive is
played in a loop at FPS (25) for SECONDS, frame numbers counting on across loops, a preview every
5th frame (the encoder's default rate at 25 fps), so the uplink sees what a robot's encoder and
scorer send, at a fraction of their CPU.  At the end it prints one JSON line: the interesting
frames it published, in order.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shared.config import load_deploy  # noqa: E402
from shared.keys import Keys  # noqa: E402
from shared.transport import FRAMED, JSON, open_session, zenoh_config  # noqa: E402
from shared.wire import Preview, Score, encode, to_json  # noqa: E402

PREVIEW_EVERY = 5


def main(config: str, drive: str, seconds: float, fps: float = 25.0) -> None:
    deploy = load_deploy(config, environ={})
    keys = Keys(deploy.robot, deploy.prefix)
    frames = json.loads((Path(drive) / "scores.json").read_text())
    jpegs = [(Path(drive) / f"{i}.jpg").read_bytes() for i in range(len(frames))]
    z = deploy.zenoh.model_copy(update={"mode": "client"})
    with open_session(zenoh_config(z, listen=[]), "player") as session:
        score_pub = session.declare_publisher(keys.score("front"), encoding=JSON)
        preview_pub = session.declare_publisher(keys.preview("front"), encoding=FRAMED)
        t0, seq, flagged = time.monotonic(), 0, []
        while time.monotonic() - t0 < seconds:
            f = frames[seq % len(frames)]
            now = time.time()
            if seq % PREVIEW_EVERY == 0:
                preview_pub.put(encode(Preview(camera="front", seq=seq, capture_time=now, width=f["width"],
                                               height=f["height"]), jpegs[seq % len(frames)]))
            score_pub.put(to_json(Score(camera="front", seq=seq, capture_time=now, raw=f["raw"], score=f["score"],
                                        rank=f["rank"], window=100, interesting=f["interesting"], map=f["map"])))
            if f["interesting"]:
                flagged.append(seq)
            seq += 1
            time.sleep(max(0.0, t0 + seq / fps - time.monotonic()))
        time.sleep(0.5)
    print(json.dumps({"frames": seq, "interesting": flagged}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]), *(float(a) for a in sys.argv[4:5]))
