"""Every ivm setting in one pydantic model: file (YAML/JSON), then environment, then flags.

Precedence: defaults < config file < ``IVM_<FIELD>`` environment variables < CLI flags.
An invalid value is refused with a one-line message naming the field.

Example::

    >>> cfg = load_config(overrides={"read_rate": 2.0})
    >>> cfg.read_rate, cfg.write_rate, cfg.memory_size
    (2.0, 5.0, 1000)
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .security import CERTS_ENV, SERVICE_CONNECT_TIMEOUT_MS, SecuritySettings, check_endpoints

ENV_PREFIX = "IVM_"
MAX_RATE = 1000.0  # reading and writing rates: gamma in (0, 1000]; rate * tan(~pi/2) stays finite in float32
MAX_SEED = 2**63 - 1  # a seed torch's generator takes
MOTION_CHANNELS = 12  # local mode with motion: the encoder appends this many channels (services/encoder/motion.py)


class ConfigError(ValueError):
    """A configuration value or file is invalid."""


# Presets: what ``preset`` sets unless a setting is given explicitly.  "local" (the default) finds
# what is new in a part of the view; "paper" is the paper's whole-frame method as published.
PRESETS: dict[str, dict[str, Any]] = {
    "local": {"mode": "local", "backbone": "efficientnet-lite0-local", "motion": True, "write_delay": 0,
              "decision": "event", "interest_floor": 1.5},
    "paper": {"mode": "paper", "backbone": "efficientnet-lite0", "motion": False, "write_delay": 0,
              "decision": "rank", "interest_floor": None},
}
LOCAL = PRESETS["local"]  # the default preset: its values are the fields' defaults, written once


class IvmConfig(BaseModel):
    """All settings of the pipeline; ``preset`` picks the method (see ``PRESETS``)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    # Each description is the one text of a setting: `ivm --help` shows it with the default (ivm/settings.py
    # makes the flags from these fields), and the README's settings table is generated from it.
    preset: Literal["local", "paper"] = Field("local", description="local: patch and motion novelty; paper: the "
                                              "paper's whole-frame memory (each sets mode, backbone, motion, "
                                              "write_delay, decision and interest_floor unless they are given)")
    mode: Literal["local", "paper"] = Field(LOCAL["mode"],
        description="local: patch memories; paper: whole-frame cubes "
                    "(set by the preset)")
    motion: bool = Field(LOCAL["motion"], description="local: optical-flow motion as a second cue beside appearance")
    write_delay: int = Field(LOCAL["write_delay"], ge=0, le=100_000,
        description="local: frames between reading and writing a frame "
                    "(the time scale on which interest fades; 0: at once)")
    patch_memory_size: int = Field(16384, ge=16, le=1_000_000, description="local: cubes (patches) of the "
                                   "appearance memory")
    motion_memory_size: int = Field(2048, ge=16, le=1_000_000, description="local: cubes of the motion memory")
    memory_search: Literal["auto", "graph", "exact"] = Field("auto", description="local: how a key's most similar "
                                                             "cubes are found: graph (an HNSW index, every "
                                                             "candidate re-scored exactly), exact (every cube), "
                                                             "auto (the graph for memories of 4096 cubes or more)")
    match: float = Field(0.9, ge=-1, le=1, description="local: a patch less similar (cosine) than this to every "
                         "stored one takes a free cube")
    familiar_after: float = Field(3.0, ge=1, le=10_000, description="local: frames over which a new scene or "
                                  "object becomes familiar")
    pool_top: int = Field(5, ge=1, description="local: frame score = mean of the K most novel cells (plus half "
                          "the mean of all cells above 0)")
    motion_weight: float = Field(6.0, ge=0, le=100, description="local: weight of motion's novelty against "
                                 "appearance's, which counts 1 (chosen on UCSD Ped2 and the recall cases, "
                                 "bench/README.md)")
    map_horizon: int = Field(100, ge=0, le=100_000, description="local: the map shows what is new against the "
                             "memory of N written frames ago (0: the score's own map)")
    interest_floor: float | None = Field(LOCAL["interest_floor"], ge=-1e6, le=1e6,
        description="a frame is interesting only at this "
                    "absolute score or more (local scale: 1 = one region as new as an unseen "
                    "patch); none: the window's rank alone")
    decision: Literal["event", "rank"] = Field(LOCAL["decision"],
        description="interesting = starts one of the window's "
                    "top-K distinct events (event) or ranks in its top K (rank)")
    read_rate: float = Field(5.0, gt=0, le=MAX_RATE, description="gamma_r, reading rate of eq. (5)")
    write_rate: float = Field(5.0, gt=0, le=MAX_RATE, description="gamma_w, writing rate of eq. (2)")
    memory_size: int = Field(1000, ge=1, description="paper: n, number of memory cubes")
    cube_size: tuple[int, int] | None = Field(None, description="paper: HxW of a memory cube, e.g. 5x5 (none: the "
                                              "whole feature map)")
    cube_reduce: Literal["max", "mean"] = Field("max", description="paper: frame score from its cubes' scores")
    input_size: int = Field(320, ge=32, description="frames resized to this square size (320: 10x10 "
                          "features, 20x20 patches in local mode)")
    backbone: Literal["efficientnet-lite0-local", "efficientnet-lite0", "efficientnet-lite0-head", "vgg16"] = Field(
        LOCAL["backbone"], description="efficientnet-lite0-local: blocks 4+7+10 at stride 16 (232 x 20 x "
        "20 at 320 px); efficientnet-lite0: its last block (320 channels); efficientnet-lite0-head: 1280 channels; "
        "vgg16: the paper's (needs weights)")
    weights: str | None = Field(None, description="backbone weights file (required for vgg16)")
    model: str | None = Field(None, description="a train-long model file: its encoder makes the features (the "
                              "long-term stage; its decoder reports learn-short's reconstruction loss)")
    window: int = Field(100, ge=1, description="ranking window in frames")
    top_k: int = Field(5, ge=1, description="interesting = top K of the window")
    smoothing: int = Field(1, ge=1, description="moving-average window of scores (1: none)")
    top_separation: int = Field(10, ge=0, description="top frames are distinct events this many frames apart")
    translation: bool = Field(True, description="paper: read with translation invariance (off, an ablation: "
                              "plain cosine)")
    tangent: bool = Field(True, description="write with the tangent, eq. (2) (off, an ablation: softmax(gamma D), "
                          "eq. (9))")
    seed: int = Field(0, ge=0, le=MAX_SEED, description="seed of the initial memory")
    device: str = Field("cpu", description="cpu, cuda, cuda:N or mps")
    encoder_runtime: Literal["auto", "openvino", "torch"] = Field(
        "auto", description="where the encoder runs: openvino (a CPU only; the same features, ~2x faster), torch; "
        "auto: openvino on a CPU where it is installed, else torch")
    state_dtype: Literal["float32", "float64", "float16", "bfloat16"] = Field("float32", description="paper: the "
                                                                              "memory state's dtype (products "
                                                                              "accumulated in float32; the local "
                                                                              "patch memories are float32)")
    wire_dtype: Literal["float32", "float16"] = Field("float32", description="the features' dtype on the wire "
                                                      "(float16: half a camera board's bytes; the memory computes "
                                                      "in float32)")
    batch_size: int = Field(8, ge=1, description="frames per encoder pass")
    stride: int = Field(1, ge=1, description="keep every stride-th frame of the source")

    @model_validator(mode="before")
    @classmethod
    def _preset(cls, data: Any) -> Any:
        if isinstance(data, dict):
            preset = data.get("preset", "local")
            if preset in PRESETS:
                data = {**PRESETS[preset], **data}
        return data

    @model_validator(mode="after")
    def _state_dtype_of_the_paper_memory(self) -> IvmConfig:
        if self.mode == "local" and self.state_dtype != "float32":
            raise ValueError(f"state_dtype {self.state_dtype}: only the paper mode's memory has a half or double "
                             "precision state (the local patch memories are float32); use --preset paper")
        return self

    @field_validator("cube_size", mode="before")
    @classmethod
    def _cube(cls, v: Any) -> Any:
        if isinstance(v, str):
            v = v.strip().lower()
            if v in ("", "none", "full"):
                return None
            v = [int(p) for p in v.replace("x", ",").split(",")]
        if isinstance(v, int):
            v = (v, v)
        if v is not None and (len(v) != 2 or min(v) < 1):
            raise ValueError("must be two positive integers (h, w), e.g. 5x5")
        return v

    @field_validator("device")
    @classmethod
    def _device(cls, v: str) -> str:
        if not (v == "cpu" or v.startswith("cuda") or v == "mps"):
            raise ValueError("must be 'cpu', 'cuda', 'cuda:N' or 'mps'")
        return v


def _format_error(e: ValidationError, source: str) -> str:
    err = e.errors()[0]
    field = ".".join(str(p) for p in err["loc"]) or "config"
    return f"invalid config value for '{field}' ({source}): {err['msg']}; got {err.get('input')!r}"


def read_config_file(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"config file {path}: cannot read ({e.strerror})") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml
            data = yaml.safe_load(text)
    except Exception as e:  # noqa: BLE001 - yaml and json raise different types
        raise ConfigError(f"config file {path}: not valid {path.suffix.lstrip('.') or 'YAML'} "
                          f"({type(e).__name__})") from None
    data = data or {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a mapping of settings at the top level")
    return data


def env_overrides(environ: Mapping[str, str] | None = None, fields: set[str] | None = None) -> dict[str, Any]:
    """``IVM_READ_RATE=2`` -> {"read_rate": "2"}; only names of known fields are taken."""
    environ = os.environ if environ is None else environ
    fields = set(IvmConfig.model_fields) if fields is None else fields
    out: dict[str, Any] = {}
    for key, value in environ.items():
        if key.startswith(ENV_PREFIX):
            name = key[len(ENV_PREFIX):].lower()
            if name in fields:
                out[name] = value
    return out


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None,
                environ: Mapping[str, str] | None = None) -> IvmConfig:
    """Defaults < file < environment < overrides (flags; None values are skipped)."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path:
        data.update(read_config_file(path))
        source = f"file {path}"
    env = env_overrides(environ)
    data.update(env)
    flags = {k: v for k, v in (overrides or {}).items() if v is not None}
    data.update(flags)
    try:
        return IvmConfig.model_validate(data)
    except ValidationError as e:
        field = str(e.errors()[0]["loc"][0]) if e.errors()[0]["loc"] else ""
        where = "flag" if field in flags else ("environment " + ENV_PREFIX + field.upper()) if field in env else source
        raise ConfigError(_format_error(e, where)) from None


# ---------------------------------------------------------------------------- services (Zenoh)
def _name(v: str) -> str:
    from .keys import check_name
    return check_name(v)


Name = Annotated[str, AfterValidator(_name)]  # a robot, camera or memory name: one key chunk


class ZenohSettings(BaseModel):
    """How a service's Zenoh session is opened (mode, endpoints); scouting by multicast is off."""

    model_config = ConfigDict(extra="forbid")
    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"],
                               description="endpoints to connect to (the hub or router)")
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:0"],
                              description="endpoints to listen on; always explicit (loopback by default)")
    multicast_scouting: bool = False
    lease_ms: int | None = Field(None, ge=500, le=600_000, description="a peer or router silent this long is gone "
                                 "and its session closed (Zenoh's default 10000); a board's link that drops is "
                                 "noticed this fast")
    reconnect_ms: int | None = Field(None, ge=50, le=60_000, description="a lost connect endpoint is retried at "
                                     "least this often (Zenoh's default: 1 s, doubling to 4 s)")
    shared_memory: bool | None = Field(None, description="Zenoh's shared memory between processes of one host "
                                       "(on by default); boards are separate hosts: false keeps every byte on the "
                                       "link, as on the robot")
    wait_for_router_ms: int = Field(SERVICE_CONNECT_TIMEOUT_MS, ge=0, le=3_600_000, description="a service (not a "
                                    "command-line client, which fails at once) waits this long for its router at "
                                    "start")
    config_file: str | None = Field(None, description="a Zenoh JSON5 config, used as written: mode, endpoints and "
                                    "scouting above apply only where set explicitly (TLS, auth, ACL, ROS routers)")
    cfg: list[str] = Field(default_factory=list, description="KEY:VALUE overrides applied last, VALUE in JSON5, as "
                           "zenoh-python's --cfg (e.g. 'transport/link/tx/lease:1000')")

    @field_validator("cfg")
    @classmethod
    def _cfg(cls, v: list[str]) -> list[str]:
        for item in v:
            key, sep, value = item.partition(":")
            if not sep or not key or not value:
                raise ValueError(f"{item!r}: expected KEY:VALUE, e.g. 'transport/link/tx/lease:1000'")
        return v

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            if "/" not in e or not e.split("/", 1)[1]:
                raise ValueError(f"endpoint {e!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
        return v


class CameraSettings(BaseModel):
    """One camera of the encoder service."""

    model_config = ConfigDict(extra="forbid")
    name: Name
    source: str = Field(description="video file, image folder, camera index, rtsp/http URL, ROS bag, zenoh/KEY "
                        "or ros2:/TOPIC")
    realtime: bool | None = Field(None, description="drop frames when behind (latest wins); default: live "
                                  "sources yes, files no (every frame, in lock-step)")
    loop: bool = Field(False, description="replay a finite source from the start when it ends")
    stride: int = Field(1, ge=1)
    limit: int | None = Field(None, ge=1, description="stop after this many frames")
    topic: str | None = Field(None, description="a bag's image topic (default: its only one)")

    @property
    def live(self) -> bool:
        return self.source.isdigit() or "://" in self.source or self.source.startswith(("zenoh/", "ros2:"))


class EncoderSettings(BaseModel):
    """The encoder service's flow control: how far it may run ahead of the memory."""

    model_config = ConfigDict(extra="forbid")
    in_flight: int = Field(2, ge=0, le=64, description="frames of a camera sent and not yet scored by a memory "
                           "(its raw score seen); beyond, the encoder waits (files) or the camera's newest frame "
                           "waits in its slot and older ones are dropped (live). 0: no limit")
    in_flight_total: int = Field(2, ge=0, le=1024, description="frames sent and not yet scored over all the "
                                 "encoder's cameras (0: no such limit); the camera served least recently goes "
                                 "next")
    ack_timeout: float = Field(2.0, gt=0, le=60, description="seconds after which a frame still unscored no longer "
                               "counts as in flight (a memory that refused it or restarted)")


class MemorySettings(BaseModel):
    """One named memory of the memory service, and the cameras it serves."""

    model_config = ConfigDict(extra="forbid")
    name: Name = "main"
    cameras: list[str] = Field(default_factory=lambda: ["*"], description="camera names, or '*' for all")
    file: str | None = Field(None, description="loaded at start if it exists, saved atomically to")
    save_every: float = Field(5.0, gt=0, description="seconds between saves while it changes")
    replay_budget: float = Field(1.0, gt=0, le=3600, description="seconds a restart may spend replaying the log: "
                                 "saved sooner than save_every when replaying its frames would take longer")
    queue: int = Field(32, ge=1, description="frames waiting at most; the oldest is dropped beyond")
    feedback_frames: int = Field(128, ge=0, le=10_000, description="each camera's last frames whose features "
                                 "are kept (float16) for the operator's feedback on them (0: no feedback)")

    def serves(self, camera: str) -> bool:
        return "*" in self.cameras or camera in self.cameras


class ScorerSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    results_dir: str | None = Field(None, description="write <camera>.txt in the SubT results format here")


class Ros2Settings(BaseModel):
    """The ROS 2 bridge (``ivm ros2``): scores, events and heat maps as ROS 2 topics over rmw_zenoh."""

    model_config = ConfigDict(extra="forbid")
    domain_id: int | None = Field(None, ge=0, le=232, description="ROS domain (default: ROS_DOMAIN_ID, else 0)")
    namespace: str = Field("/ivm", description="topics are <namespace>/<camera>/{score,event,heatmap/compressed}")
    node: str = Field("ivm", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", description="the ROS node name ROS tools show")
    heatmap: bool = Field(True, description="publish the heat-map overlay (local preset: the novelty map) on the "
                          "encoder's previews (web.preview_fps a second)")
    distro: Literal["jazzy", "humble"] = Field("jazzy", description="jazzy (and later): RIHS01 type hashes in the "
                                               "keys, 16-byte GIDs; humble: 'TypeHashNotSupported', 24-byte GIDs")

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, v: str) -> str:
        from .rmw import RosError, check_topic
        try:
            return check_topic(v)
        except RosError as e:
            raise ValueError(str(e)) from None


class WebSettings(BaseModel):
    """The live web view (``ivm web``, ``ivm up --web``) and the previews the encoder sends it."""

    model_config = ConfigDict(extra="forbid")
    host: str = Field("127.0.0.1", description="ivm web listens here (loopback by default; beyond it, use a secure "
                      "deployment: HTTPS and a login)")
    names: list[str] = Field(default_factory=list, description="the names browsers reach ivm web by (its Host "
                             "header; loopback's and web.host are always accepted), e.g. [main-board.local]")
    users: str | None = Field(None, description="the users file of `ivm web-user` (a login for people); a secure "
                              "deployment needs one (default: the certificate folder's https/users.json)")
    port: int = Field(8080, ge=0, le=65535, description="ivm web's HTTP port (0: any free one)")
    preview_fps: float = Field(5.0, ge=0, le=30, description="encoder: at most this many previews a second per "
                               "camera, only while someone subscribes (0: none)")
    preview_width: int = Field(320, ge=32, le=1920, description="encoder: previews are at most this wide")
    timeline: int = Field(600, ge=10, le=100_000, description="scores kept per camera for the timeline")
    gallery: int = Field(48, ge=1, le=10_000, description="interesting events kept in the gallery")
    gallery_min_score: float = Field(0.0, description="events scoring this or less (no more novel than a normal "
                                     "frame, on the local preset's scale) are left out of the gallery")
    map_range: tuple[float, float] = Field((1.0, 6.0), description="the novelty map's colour scale, the same for "
                                           "every frame: lo and below is not coloured, hi and above is red")

    @field_validator("map_range")
    @classmethod
    def _map_range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (math.isfinite(v[0]) and math.isfinite(v[1]) and v[0] < v[1]):
            raise ValueError(f"map_range {list(v)}: expected [lo, hi], finite, lo < hi")
        return v


class FoxgloveSettings(BaseModel):
    """Foxglove: the live WebSocket server (``ivm foxglove``, ``ivm up --foxglove``) and MCAP recordings."""

    model_config = ConfigDict(extra="forbid")
    host: str = Field("127.0.0.1", description="the Foxglove WebSocket server listens here (loopback by default; "
                      "a secure deployment's listens on loopback only: its clients have no login)")
    port: int = Field(8765, ge=0, le=65535, description="the Foxglove WebSocket server's port (Foxglove's default "
                      "8765; 0: any free one)")
    backlog: int = Field(64, ge=1, le=100_000, description="messages queued per Foxglove client; a slow client "
                         "loses the oldest beyond this, and slows nothing")
    frame_width: int = Field(640, ge=32, le=4096, description="ivm run --mcap: frames are recorded at most this wide")
    origins: list[str] = Field(default_factory=lambda: ["https://app.foxglove.dev"], description="the browser "
                               "pages (their Origin, scheme://host[:port]) that may connect to the Foxglove server; "
                               "a client that is not a page sends no Origin and may")


class FleetSettings(BaseModel):
    """A robot of a fleet (``uplink`` service) or its base station (``base`` service); see deploy/fleet/."""

    model_config = ConfigDict(extra="forbid")
    base: Name = Field("base", description="the base station's name: its keys are <prefix>/<base>/fleet/...")
    connect: list[str] = Field(default_factory=list, description="this board's router connects to these routers "
                               "(a robot: the base's; Zenoh's router-to-router routing, nothing relayed by ivm)")
    uplink_kbps: float = Field(256.0, gt=0, le=1_000_000, description="robot: the uplink's budget on the link to "
                               "the base, kbit/s of events (JPEG, map, header)")
    horizon_s: float = Field(60.0, gt=0, le=86_400, description="robot: a backlog the budget sends within this "
                             "long goes oldest first; a larger one goes highest score first")
    queue_dir: str | None = Field(None, description="robot: the events waiting for the base, one file each "
                                  "(default: <run dir>/uplink, or a temporary folder)")
    queue_events: int = Field(1000, ge=1, le=1_000_000, description="robot: events kept waiting at most; beyond, "
                              "the lowest-scored waiting one is shed (counted)")
    queue_mb: float = Field(64.0, gt=0, le=100_000, description="robot: bytes of waiting events at most (MB)")
    jpeg_bytes: int = Field(24_000, ge=2_000, le=1_000_000, description="robot: an event's JPEG is at most this "
                            "large (re-encoded smaller when the preview is larger)")
    ack_timeout: float = Field(10.0, gt=0, le=600, description="robot: seconds to wait for the base's "
                               "acknowledgement before sending the event again")
    store_dir: str | None = Field(None, description="base: where the fleet's events are kept (default: <run "
                                  "dir>/fleet, or a temporary folder)")


class DeployConfig(BaseModel):
    """Where the services run and how they talk (a YAML file; see deploy/)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)
    robot: Name = "robot"
    prefix: str = "ivm"
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    hub: list[str] | None = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"],
                                  description="ivm up's own session listens here (peers meet there)")
    router: list[str] | None = Field(None, description="ivm up starts a Python Zenoh router listening here")
    services: list[Literal["encoder", "memory", "scorer", "ros2", "uplink", "base"]] = Field(
        default_factory=lambda: ["encoder", "memory", "scorer"], description="what ivm up starts (ros2: the bridge; "
        "uplink: a fleet robot's events to the base; base: the base station's store)")
    cameras: list[CameraSettings] = Field(default_factory=list)
    encoder: EncoderSettings = Field(default_factory=EncoderSettings)
    memories: list[MemorySettings] = Field(default_factory=lambda: [MemorySettings()])
    scorer: ScorerSettings = Field(default_factory=ScorerSettings)
    ros2: Ros2Settings = Field(default_factory=Ros2Settings)
    web: WebSettings = Field(default_factory=WebSettings)
    foxglove: FoxgloveSettings = Field(default_factory=FoxgloveSettings)
    settings: IvmConfig = Field(default_factory=IvmConfig)
    torch_threads: int = Field(0, ge=0, description="torch threads per service (0: torch's default; ivm up "
                               "running the encoder and the memory together makes it 1)")
    fleet: FleetSettings = Field(default_factory=FleetSettings)
    security: SecuritySettings | None = Field(None, description="mutual TLS and the router's access control "
                                              "(deploy/secure/, shared/security.py); none: plain TCP")

    @field_validator("memories", "cameras")
    @classmethod
    def _unique(cls, v: list, info) -> list:
        names = [m.name for m in v]
        if len(set(names)) != len(names):
            raise ValueError(f"{info.field_name[:-1]} names must be unique, got {names}")
        return v

    @model_validator(mode="after")
    def _secure(self) -> DeployConfig:
        if self.security is not None:
            if self.hub:
                raise ValueError("security: set hub: null (every process is a TLS client of the router)")
            if self.zenoh.mode != "client" or self.zenoh.listen:
                raise ValueError("security: set zenoh.mode: client and zenoh.listen: [] (every process is a TLS "
                                 "client of the router, none listens)")
            check_endpoints(self.zenoh.connect, "zenoh.connect")
            check_endpoints(self.router or [], "router")
            check_endpoints(self.fleet.connect, "fleet.connect")
        return self

    def memory_for(self, camera: str) -> MemorySettings | None:
        """The memory that serves a camera: the first that names it, else the first with '*'."""
        named = [m for m in self.memories if camera in m.cameras]
        return (named or [m for m in self.memories if "*" in m.cameras] or [None])[0]


DEPLOY_ENV = {"IVM_ROBOT": "robot", "IVM_PREFIX": "prefix", "IVM_MODE": "zenoh.mode",
              "IVM_CONNECT": "zenoh.connect", "IVM_LISTEN": "zenoh.listen", "IVM_ZENOH_CONFIG": "zenoh.config_file"}


def load_deploy(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None,
                environ: Mapping[str, str] | None = None) -> DeployConfig:
    """Defaults < file < environment (IVM_ROBOT, IVM_CONNECT=a,b, IVM_<SETTING>...) < overrides.

    ``overrides`` use dotted names: {"zenoh.connect": [...], "robot": "r1", "settings.read_rate": 2}.
    """
    environ = os.environ if environ is None else environ
    data: dict[str, Any] = read_config_file(path) if path else {}
    source = f"file {path}" if path else "defaults"
    layers: list[tuple[str, dict[str, Any]]] = []
    env = {dotted: (environ[k].split(",") if dotted.endswith(("connect", "listen")) else environ[k])
           for k, dotted in DEPLOY_ENV.items() if environ.get(k)}
    env.update({f"settings.{k}": v for k, v in env_overrides(environ).items()})
    if isinstance(data.get("security"), dict) and environ.get(CERTS_ENV):
        env["security.certs"] = environ[CERTS_ENV]  # the certificate folder of a secure deployment
    layers.append(("environment", env))
    layers.append(("flag", {k: v for k, v in (overrides or {}).items() if v is not None}))
    origin: dict[str, str] = {}
    for where, layer in layers:
        for dotted, value in layer.items():
            node = data
            *parents, leaf = dotted.split(".")
            for p in parents:
                node = node.setdefault(p, {}) if isinstance(node.get(p, {}), dict) else node
            node[leaf] = value
            origin[dotted.split(".")[0]] = where
    try:
        return DeployConfig.model_validate(data)
    except ValidationError as e:
        loc = e.errors()[0]["loc"]
        where = origin.get(str(loc[0]) if loc else "", source)
        raise ConfigError(_format_error(e, where)) from None
