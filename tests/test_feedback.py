"""The operator's feedback on a frame: "not interesting" is learned (written, logged, replayed after a restart),
"interesting" pins its patches (never evicted); both counted in the memory's state."""

from __future__ import annotations

import pytest
import torch

from services.memory.local import LocalNovelty
from services.memory.node import MemoryNode
from services.memory.patches import PatchMemory
from shared.config import IvmConfig, MemorySettings
from shared.wire import Features, FeedbackRequest, WireError, to_json


def frame(seed: int, c: int = 16, h: int = 3, w: int = 4) -> torch.Tensor:
    return torch.rand(1, c, h, w, generator=torch.Generator().manual_seed(seed))


def test_a_pinned_cube_is_never_evicted():
    mem = PatchMemory(4, 8, match=0.99)
    keys = torch.eye(8)[:4] + 0.01
    mem.write(keys)
    assert mem.used == 4 and mem.pin(keys[:1]) == 1 and mem.pin(keys[:1]) == 0  # pinned once
    kept = mem.state[0].clone()
    for i in range(3):  # full: new keys take the least recently used cubes, never the pinned one
        mem.write(torch.eye(8)[4 + i:5 + i] * 2 + 0.3)
    assert torch.equal(mem.state[0], kept)
    assert mem.pinned[:mem.used].sum() == 1
    back = PatchMemory.from_bytes(mem.to_bytes())
    assert torch.equal(back.pinned, mem.pinned)


def test_local_feedback_learns_or_pins_and_counts():
    nov = LocalNovelty(4, 12, memory_size=64, motion_memory_size=32)
    x, y = frame(1)[0], frame(2)[0]
    nov.step(y)
    before = nov.read(x).score
    nov.feedback(x, interesting=False)
    assert nov.read(x).score < before and nov.writes == 2  # learned: written at once
    nov.feedback(y, interesting=True)
    assert nov.pinned() > 0 and nov.feedback_counts == {"interesting": 1, "not_interesting": 1}
    back = LocalNovelty.from_bytes(nov.to_bytes())
    assert back.pinned() == nov.pinned() and back.feedback_counts == nov.feedback_counts


def test_the_memory_service_acts_on_a_kept_frame_logs_it_and_replays_it(tmp_path):
    cfg = IvmConfig(patch_memory_size=64, motion_memory_size=32)
    settings = MemorySettings(name="m", file=str(tmp_path / "m.ivm"), feedback_frames=3)
    node = MemoryNode(settings, cfg, 16, (3, 4))
    for seq in range(5):
        node.online([(Features(camera="c", seq=seq, capture_time=0.0, backbone=""), frame(seq))])
    assert sorted(node.kept["c"]) == [2, 3, 4]  # bounded
    with pytest.raises(WireError, match="frame 0 of camera 'c' is not kept.*frames 2..4"):
        node.feedback(to_json(FeedbackRequest(camera="c", seq=0, interesting=False)))
    st = node.feedback(to_json(FeedbackRequest(camera="c", seq=3, interesting=False)))
    assert st.feedback == {"interesting": 0, "not_interesting": 1} and st.writes == 6
    st = node.feedback(to_json(FeedbackRequest(camera="c", seq=4, interesting=True)))
    assert st.feedback == {"interesting": 1, "not_interesting": 1} and st.pinned > 0
    # a restart (no save since): the snapshot and the log, the feedback replayed with its features
    back = MemoryNode(settings, cfg, 16, (3, 4))
    again = back.state()
    assert (again.writes, again.feedback, again.pinned, again.cubes_in_use) == (st.writes, st.feedback, st.pinned,
                                                                                 st.cubes_in_use)
    assert torch.equal(back.memory.mems["appearance"].state, node.memory.mems["appearance"].state)


def test_a_paper_memory_refuses_feedback_in_one_line():
    node = MemoryNode(MemorySettings(name="m"), IvmConfig(preset="paper", memory_size=10), 8, (2, 2), backbone="b")
    with pytest.raises(WireError, match="only the local preset"):
        node.feedback(to_json(FeedbackRequest(camera="c", seq=0, interesting=False)))
