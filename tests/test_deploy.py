"""The shipped deploy files say what they must: each is what its comments claim, names services, commands and
settings that exist, and starts what it says it starts (loading without an error proves none of that)."""

from __future__ import annotations

import configparser
import re
import sys
import types
from pathlib import Path

from ivm.cli import build_parser
from ivm.supervisor import FIRST_BACKOFF, MAX_BACKOFF, RESTART_WINDOW
from shared.config import DEPLOY_ENV, load_deploy

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"


def test_local_yaml_is_the_embedded_default():
    """deploy/local.yaml says it is "what `ivm up` uses with no config": every value the same as no file at all."""
    assert load_deploy(DEPLOY / "local.yaml", environ={}) == load_deploy(None, environ={})
    assert load_deploy(DEPLOY / "local.yaml", environ={}) != load_deploy(DEPLOY / "robot/main-board.yaml",
                                                                         environ={})  # the comparison can fail


def _unit() -> tuple[str, configparser.ConfigParser]:
    text = (DEPLOY / "systemd/ivm@.service").read_text()
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # keys as systemd spells them
    unit.read_string(text)
    return text, unit


def test_the_systemd_unit_runs_each_service_the_boards_deploy_files_name():
    """ivm@.service: ExecStart is ``ivm %i -c /etc/ivm/ivm.yaml``; each instance its comments enable is an ivm
    command that takes that file, and the instances of each board are what that board's deploy file runs."""
    text, unit = _unit()
    exe, inst, *args = unit["Service"]["ExecStart"].split()
    assert exe.endswith("/bin/ivm") and inst == "%i" and args == ["-c", "/etc/ivm/ivm.yaml"]
    boards = {}
    for line in text.splitlines():
        if m := re.match(r"#\s+sudo systemctl enable --now ((?:ivm@\w+\s*)+)#\s*(main|camera) board", line):
            boards[m.group(2)] = [i.removeprefix("ivm@") for i in m.group(1).split()]
    assert boards == {"main": ["router", "memory", "scorer"], "camera": ["encoder"]}, boards
    parser = build_parser()
    for name in boards["main"] + boards["camera"]:  # %i as systemd fills it in
        parsed = parser.parse_args([name, *args])
        assert (parsed.cmd, parsed.config) == (name, "/etc/ivm/ivm.yaml")
    for board, instances in boards.items():
        d = load_deploy(DEPLOY / f"robot/{board}-board.yaml", environ={})
        runs = [*(["router"] if d.router else []), *d.services]
        assert sorted(runs) == sorted(instances), (board, runs)
    assert "cp deploy/robot/main-board.yaml /etc/ivm/ivm.yaml" in text  # the file the units read, as shipped


def test_the_systemd_unit_restarts_as_ivm_up_does_and_its_env_file_names_real_variables():
    """The unit's comments: restarted at most 5 times in 60 s, back-off 0.5 s .. 30 s (ivm up's policy), and
    /etc/ivm/ivm.env may set IVM_CONNECT, IVM_ROBOT: variables the services read."""
    text, unit = _unit()
    svc, head = unit["Service"], unit["Unit"]
    assert int(head["StartLimitIntervalSec"]) == RESTART_WINDOW
    assert int(head["StartLimitBurst"]) == build_parser().parse_args(["up"]).max_restarts
    assert float(svc["RestartSec"]) == FIRST_BACKOFF and float(svc["RestartMaxDelaySec"]) == MAX_BACKOFF
    assert svc["Restart"] == "on-failure" and svc["KillSignal"] == "SIGTERM"
    named = set(re.findall(r"\bIVM_[A-Z_]+\b", text.split("[Unit]")[0])) - {"IVM_"}
    assert named and named <= set(DEPLOY_ENV), named - set(DEPLOY_ENV)
    env = {"IVM_ROBOT": "rover9", "IVM_CONNECT": "tcp/10.0.0.1:7447"}
    d = load_deploy(DEPLOY / "robot/camera-board.yaml", environ=env)  # what the env file does to a board's file
    assert d.robot == "rover9" and d.zenoh.connect == ["tcp/10.0.0.1:7447"]


class _Recorded:
    """A stand-in for one ROS 2 launch action or substitution: its arguments, kept (ROS is not installed here)."""

    def __init__(self, *args, **kwargs) -> None:
        self.args, self.kwargs = args, kwargs


def test_the_ros2_launch_file_runs_ivm_up_on_the_shipped_robot_file(monkeypatch):
    """ivm.launch.py, run with recording stand-ins for ROS 2's ``launch`` package: one process, ``ivm up -c
    CONFIG``, a command line ivm's parser takes, CONFIG defaulting to where deploy/ros2/robot.yaml says to put it."""
    mods = {name: types.ModuleType(name) for name in ("launch", "launch.actions", "launch.substitutions")}
    mods["launch"].LaunchDescription = _Recorded
    mods["launch.actions"].DeclareLaunchArgument = _Recorded
    mods["launch.actions"].ExecuteProcess = _Recorded
    mods["launch.substitutions"].LaunchConfiguration = _Recorded
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)
    scope: dict = {}
    exec(compile((DEPLOY / "ros2/ivm.launch.py").read_text(), "ivm.launch.py", "exec"), scope)  # noqa: S102
    [actions] = scope["generate_launch_description"]().args
    declared = {a.args[0]: a.kwargs["default_value"] for a in actions if a.kwargs.get("default_value")}
    [proc] = [a for a in actions if "cmd" in a.kwargs]

    def value(x) -> str:  # a LaunchConfiguration stands for its argument's default
        return declared[x.args[0]] if isinstance(x, _Recorded) else x
    cmd = [value(x) for x in proc.kwargs["cmd"]]
    assert cmd == ["ivm", "up", "-c", "/etc/ivm/robot.yaml"], cmd
    assert float(proc.kwargs["sigterm_timeout"]) >= 30  # the memory's save on SIGTERM has its time
    parsed = build_parser().parse_args(cmd[1:])
    assert (parsed.cmd, parsed.config) == ("up", "/etc/ivm/robot.yaml")
    robot = load_deploy(DEPLOY / "ros2/robot.yaml", environ={})
    assert "ros2" in robot.services and robot.cameras and all(c.source.startswith("ros2:/") for c in robot.cameras)
    assert "/etc/ivm/robot.yaml" in (DEPLOY / "ros2/ivm.launch.py").read_text().split('"""')[1]  # as documented
