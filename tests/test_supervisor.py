"""``ivm up``'s restart policy and its deployment, without processes: events in, decisions out."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import yaml

from ivm import COMMAND
from ivm.supervisor import (
    QUIET_DONE,
    Backoff,
    CameraProgress,
    Done,
    FleetPolicy,
    GiveUp,
    Restart,
    Started,
    StartFailed,
    Supervisor,
)

SERVICES = ["encoder", "memory", "scorer"]


def running(max_restarts: int = 5, progress: CameraProgress | None = None, **kw) -> Supervisor:
    """A supervisor past its start: every service alive at t=1."""
    sup = Supervisor(SERVICES, t0=0.0, max_restarts=max_restarts, start_timeout=180.0, log_dir="/run",
                     progress=progress, **kw)
    assert sup.alive(1.0, SERVICES) == [Started(1.0)]
    return sup


def die_and_restart(sup: Supervisor, t: float, service: str = "scorer", code: int = -9) -> tuple[float, float]:
    """``service`` dies at ``t`` and is restarted when due: (its back-off, the time of the restart)."""
    [b] = sup.exited(service, code, t)
    assert isinstance(b, Backoff)
    assert sup.tick(b.at) == [Restart(service, f"ivm up: {service} restarted")]
    return b.at - t, b.at


def test_back_off_doubles_from_half_a_second_per_restart_in_the_window():
    sup = running()
    t, waits = 10.0, []
    for _ in range(5):
        wait, t = die_and_restart(sup, t)
        waits.append(wait)
        t += 1.0  # it runs a second, then dies again
    assert waits == [0.5, 1.0, 2.0, 4.0, 8.0]


def test_back_off_message_names_the_log_the_wait_and_the_count():
    sup = running()
    [b] = sup.exited("scorer", -9, 10.0)
    assert b == Backoff("scorer", 10.5, "ivm up: scorer exited with code -9 (see /run/scorer.log); restarting it in "
                                        "0.5s (restart 1 of at most 5 in 60s)")


def test_back_off_stops_growing_at_30_seconds():
    sup = running(max_restarts=10, window=1000.0)
    t, waits = 10.0, []
    for _ in range(8):
        wait, t = die_and_restart(sup, t)
        waits.append(wait)
    assert waits == [0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 30.0, 30.0]


def test_a_restart_is_not_started_before_its_back_off_ends():
    sup = running()
    sup.exited("scorer", 1, 10.0)
    assert sup.tick(10.4) == []
    assert sup.tick(10.5) == [Restart("scorer", "ivm up: scorer restarted")]
    assert sup.tick(11.0) == []  # once


def test_an_exit_already_waiting_for_its_restart_is_not_counted_again():
    sup = running()
    sup.exited("scorer", 1, 10.0)
    assert sup.handled("scorer") and not sup.handled("memory")
    assert sup.exited("scorer", 1, 10.2) == []
    assert sup.tick(10.5) == [Restart("scorer", "ivm up: scorer restarted")]
    assert not sup.handled("scorer")


def test_past_the_limit_in_the_window_it_gives_up_with_the_count():
    sup = running()
    t = 10.0
    for _ in range(5):
        _, t = die_and_restart(sup, t)
    assert sup.exited("scorer", -9, t + 1) == [GiveUp("scorer", -9, "ivm up: scorer exited with code -9 (see /run); "
                                                      "5 restarts in 60s already; stopping")]


def test_zero_restarts_gives_up_at_the_first_death():
    sup = running(max_restarts=0)
    assert sup.exited("memory", 1, 5.0) == [GiveUp("memory", 1, "ivm up: memory exited with code 1 (see /run); "
                                                   "stopping")]


def test_restarts_older_than_the_window_are_forgotten():
    sup = running()
    t = 10.0
    for _ in range(5):
        _, t = die_and_restart(sup, t)
    wait, _ = die_and_restart(sup, t + 61.0)  # every restart so far is more than 60 s old
    assert wait == 0.5


def test_each_service_has_its_own_back_off_and_count():
    sup = running()
    die_and_restart(sup, 10.0, "scorer")
    die_and_restart(sup, 11.0, "scorer")
    wait, _ = die_and_restart(sup, 12.0, "memory")
    assert wait == 0.5


def test_a_service_that_exits_with_code_0_is_restarted_too():
    sup = running()
    [b] = sup.exited("encoder", 0, 10.0)
    assert isinstance(b, Backoff) and "exited with code 0" in b.message


def test_a_death_while_starting_fails_the_start_with_the_last_log_line():
    sup = Supervisor(SERVICES, t0=0.0, max_restarts=5, start_timeout=180.0, log_dir="/run")
    assert sup.alive(1.0, ["encoder"]) == []
    assert sup.exited("memory", 2, 1.5, "ValueError: bad memory file") == [
        StartFailed("memory exited with code 2 while starting: ValueError: bad memory file")]


def test_services_not_alive_in_time_fail_the_start_naming_them():
    sup = Supervisor(SERVICES, t0=100.0, max_restarts=5, start_timeout=180.0, log_dir="/run")
    assert sup.tick(280.0, ["encoder"]) == []
    assert sup.tick(280.5, ["encoder"]) == [StartFailed("memory, scorer not alive after 180s (see /run)")]


def test_started_once_every_service_is_alive():
    sup = Supervisor(SERVICES, t0=100.0, max_restarts=5, start_timeout=180.0, log_dir="/run")
    assert sup.alive(101.0, ["encoder", "scorer"]) == []
    assert sup.alive(102.5, ["encoder", "scorer", "memory", "router"]) == [Started(2.5)]
    assert sup.tick(500.0) == []  # the start timeout no longer applies


def test_done_when_every_camera_finished_and_its_last_frame_was_scored():
    progress = CameraProgress(["front", "back"])
    sup = running(progress=progress)
    progress.status("front", "finished", 2)
    progress.status("back", "finished", 0)
    for seq in range(3):
        progress.score("front", seq)
    assert sup.tick(5.0) == []  # back's frame 0 is not scored yet
    progress.score("back", 0)
    assert sup.tick(5.5) == [Done("ivm up: every camera finished and was scored: front 3 frames, back 1 frames")]


def test_done_after_30_quiet_seconds_when_a_last_score_never_comes():
    progress = CameraProgress(["front"])
    sup = running(progress=progress)
    progress.status("front", "finished", 9)
    progress.score("front", 7)
    assert sup.tick(5.0) == [] and sup.tick(5.0 + QUIET_DONE) == []
    assert sup.tick(5.5 + QUIET_DONE) == [Done("ivm up: every camera finished and was scored: front 1 frames")]


def test_a_camera_that_opens_again_restarts_the_quiet_time():
    progress = CameraProgress(["front"])
    progress.status("front", "finished", 9)
    assert not progress.done(0.0)
    progress.status("front", "open", -1)
    assert not progress.done(20.0)
    progress.status("front", "finished", 9)
    assert not progress.done(40.0) and not progress.done(40.0 + QUIET_DONE)
    assert progress.done(40.5 + QUIET_DONE)


def test_without_exit_when_done_the_run_never_ends_by_itself():
    progress = CameraProgress(["front"])
    with_done = running(progress=progress)  # the positive control: --exit-when-done, its camera done
    progress.status("front", "finished", 0)
    progress.score("front", 0)
    assert with_done.tick(1e6) == [Done("ivm up: every camera finished and was scored: front 1 frames")]
    sup = running(progress=None)
    assert sup.tick(1e6) == [] and sup.tick(2e6) == []


def test_fleet_a_robot_that_fails_stops_everything():
    fleet = FleetPolicy(["rover1", "rover2"], exit_when_done=True, log_dir="/fleet")
    assert fleet.exited("rover2", 1, 3.0) == [GiveUp("rover2", 1, "ivm up --fleet: rover2 exited with code 1 "
                                                     "(see /fleet)")]


def test_fleet_a_robot_that_exits_0_is_not_restarted_and_waits_for_the_others():
    fleet = FleetPolicy(["rover1", "rover2"], exit_when_done=True, log_dir="/fleet")
    assert fleet.exited("rover1", 0, 3.0) == [] and fleet.handled("rover1")
    assert fleet.tick(3.5) == []
    assert fleet.exited("base", 0, 4.0) == [] and fleet.tick(4.5) == []  # the base is not a robot
    assert fleet.exited("rover2", 0, 5.0) == []
    assert fleet.tick(5.5) == [Done()]


def test_fleet_without_exit_when_done_robots_that_finished_end_nothing():
    control = FleetPolicy(["rover1"], exit_when_done=True, log_dir="/fleet")  # the same events, --exit-when-done
    assert control.exited("rover1", 0, 3.0) == [] and control.tick(3.5) == [Done()]
    fleet = FleetPolicy(["rover1"], exit_when_done=False, log_dir="/fleet")
    assert fleet.exited("rover1", 0, 3.0) == [] and fleet.handled("rover1")
    assert fleet.tick(3.5) == [] and fleet.tick(1e6) == []


def test_resolve_up_gives_the_whole_deployment_before_anything_starts(tmp_path, monkeypatch):
    from ivm.cli import build_parser
    from ivm.data import bundled_video
    from ivm.services_cli import resolve_up, write_deploy_file
    from shared.config import load_deploy
    for k in [k for k in os.environ if k.startswith("IVM_")]:
        monkeypatch.delenv(k)
    cfg = {"robot": "r7", "hub": None, "router": ["tcp/127.0.0.1:17447"],
           "zenoh": {"connect": ["tcp/127.0.0.1:17447"]}, "services": ["encoder", "memory", "scorer"]}
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(cfg))
    run = tmp_path / "run"
    args = build_parser().parse_args(["up", "-c", str(tmp_path / "r.yaml"), "--run-dir", str(run), "--web",
                                      "--web-port", "18080", "--mcap", "out.mcap", "--read-rate", "2"])
    plan = resolve_up(args)
    assert plan.run_dir == run and run.is_dir() and not plan.cfg_file.exists()  # nothing written, nothing started
    assert plan.deploy.robot == "r7" and plan.deploy.web.port == 18080 and plan.deploy.settings.read_rate == 2
    assert [(c.name, c.source) for c in plan.deploy.cameras] == [("bikes", str(bundled_video()))]
    assert plan.deploy.torch_threads == 1 and not plan.attach
    ivm = list(COMMAND)
    on = ["-c", str(run / "deploy.json")]
    assert plan.launches == [("router", [*ivm, "router", *on]), ("web", [*ivm, "web", *on]),
                             ("foxglove", [*ivm, "foxglove", *on, "--mcap", str(Path("out.mcap").resolve()),
                                           "--no-server"]),
                             ("encoder", [*ivm, "encoder", *on]), ("memory", [*ivm, "memory", *on]),
                             ("scorer", [*ivm, "scorer", *on])]
    assert plan.restart_command("foxglove") == dict(plan.launches)["foxglove"]  # with its --mcap, --no-server
    assert json.loads(plan.session.get_json("mode")) == "peer"  # ivm up's own session, beside the router
    assert json.loads(plan.session.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(plan.session.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17447"]
    write_deploy_file(plan)
    assert load_deploy(plan.cfg_file, environ={}) == plan.deploy  # what every service reads


def test_resolve_up_fails_on_a_bad_zenoh_flag_before_writing_anything(tmp_path):
    from ivm.cli import build_parser
    from ivm.services_cli import resolve_up
    args = build_parser().parse_args(["up", "--cfg", "no/such/key:1", "--run-dir", str(tmp_path / "r")])
    with pytest.raises(Exception, match="unknown key"):
        resolve_up(args)
    assert not (tmp_path / "r").exists()


def test_resolve_fleet_writes_a_file_per_station_and_an_ivm_up_of_each(tmp_path):
    from ivm.cli import build_parser
    from ivm.services_cli import resolve_fleet
    from shared.config import load_deploy
    args = build_parser().parse_args(["up", "--fleet", "2", "--fleet-port", "17600", "--run-dir", str(tmp_path),
                                      "--exit-when-done", "--max-restarts", "3"])
    plan = resolve_fleet(args)
    assert plan.files == [tmp_path / "base.json", tmp_path / "rover1.json", tmp_path / "rover2.json"]
    rover2 = load_deploy(plan.files[2], environ={})
    assert rover2.robot == "rover2" and rover2.router == ["tcp/127.0.0.1:17602"]
    assert rover2.fleet.connect == ["tcp/127.0.0.1:17600"]  # joined to the base's router
    up = [*COMMAND, "up", "--max-restarts", "3", "--start-timeout", "180.0"]
    assert plan.launches == [
        ("base", [*up, "-c", str(plan.files[0]), "--run-dir", str(tmp_path / "base")]),
        ("rover1", [*up, "-c", str(plan.files[1]), "--run-dir", str(tmp_path / "rover1"), "--exit-when-done"]),
        ("rover2", [*up, "-c", str(plan.files[2]), "--run-dir", str(tmp_path / "rover2"), "--exit-when-done"])]


def test_a_camera_that_cannot_be_opened_is_said_once_per_reason_then_its_recovery_and_its_end():
    from shared.wire import CameraStatus
    progress = CameraProgress(["front"])

    def said(state: str, message: str, t: float) -> str | None:
        return progress.said(CameraStatus(camera="front", state=state, message=message), t)

    assert said("dropped", "not opened yet", 0.0) is None  # before the first try: nothing to say
    missing = "source /x.mp4: no such file, folder, camera index or URL"
    first = said("dropped", f"{missing}; retrying in 0.5s", 1.0)
    assert first == f"ivm up: camera front: not streaming: {missing} (retrying)"
    assert said("dropped", f"{missing}; retrying in 1.0s", 1.5) is None  # the same reason, tried again
    assert said("dropped", "OSError: permission denied; retrying in 2.0s", 3.5) == (
        "ivm up: camera front: not streaming: OSError: permission denied (retrying)")  # a new reason is said
    assert said("open", "", 8.0) == "ivm up: camera front: streaming again (after 3 failed tries, 7 s)"
    assert said("open", "", 9.0) is None and progress.states["front"][0] == "open"
    assert said("finished", "250 frames", 20.0) == "ivm up: camera front: ended (250 frames)"
    assert progress.finished("front")


def test_a_service_that_cannot_start_is_said_in_one_line_its_error_or_its_exception_and_where():
    from ivm.supervisor import failure_line
    own = "12:00:01 ivm memory: loading\n12:00:02 ivm memory: error: memory file /m.npz: not an ivm memory\n"
    assert failure_line(own) == "ivm memory: error: memory file /m.npz: not an ivm memory"
    trace = ("12:00:01 ivm encoder: starting\nTraceback (most recent call last):\n"
             '  File "/usr/lib/python3/runpy.py", line 198, in _run_module_as_main\n'
             '  File "/srv/ivm/services/encoder/model.py", line 40, in load\n    raise KeyError(name)\n'
             "KeyError: 'blocks.4'\n")
    assert failure_line(trace) == "KeyError: 'blocks.4' (at services/encoder/model.py:40)"
    assert failure_line("") == "(its log is empty)" and failure_line("just a line\n") == "just a line"
