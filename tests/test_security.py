"""A secure deployment (deploy/secure/local.yaml) as users run it: real processes, TLS on loopback.

``ivm certs`` makes a CA and an identity per process and role; ``ivm up`` starts the TLS router
(mutual TLS, default-deny access control) and the services; the tests connect as each identity
(and as strangers) from their own sessions and through the command line.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
from pathlib import Path

import pytest
import yaml
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from ivm.netutil import free_port
from shared.certs import make_certs
from shared.config import ConfigError, ZenohSettings, load_deploy
from shared.keys import Keys
from shared.security import access_control, access_table
from shared.transport import RemoteError, deploy_config, get, zenoh_config
from shared.wire import CameraStatus, MemoryState, RatesRequest, RecentScores, StreamPositions, from_json, to_json
from tests.conftest import IVM, ROOT, clean_env, ivm, secure_config, wait_for

FRAMES = 20
WRITTEN = {"writes", "frames", "cubes_in_use", "nbytes", "last_write_time", "cameras", "encoder"}  # a reset changes


def session_as(endpoint: str, certs: Path | None, identity: str | None, ca: Path | None = None, **usrpwd):
    """A raw Zenoh client session with this identity's certificate (None: no certificate)."""
    conf = zenoh.Config()
    for key, value in {"mode": "client", "connect/endpoints": [endpoint], "listen/endpoints": [],
                       "scouting/multicast/enabled": False}.items():
        conf.insert_json5(key, json.dumps(value))
    tls = {"root_ca_certificate": str((ca or certs or Path()) / "ca.pem")}
    if identity:
        tls.update(connect_certificate=str(certs / identity / f"{identity}.pem"),
                   connect_private_key=str(certs / identity / f"{identity}.key"), enable_mtls=True)
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    if usrpwd:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    return zenoh.open(conf)


def refused_at_open(make) -> None:
    """Opening the session fails (an AssertionError if it opened)."""
    try:
        s = make()
    except zenoh.ZError:
        return
    s.close()
    raise AssertionError("the session opened")


def answers(session, key: str, **kw) -> list[bytes]:
    """The payloads of the replies to a query (an AssertionError on an error reply: a timeout is one)."""
    replies = list(session.get(key, timeout=5, **kw))
    assert all(r.ok is not None for r in replies), [r.err.payload.to_string() for r in replies if r.ok is None]
    return [r.ok.payload.to_bytes() for r in replies]


def refused_by_router(session, key: str) -> None:
    """A query of a session on its router that the router ended: no reply at all (one that reached someone who
    did not answer ends in an error reply "Timeout" instead; one of a session without a router ends at once,
    hence the router checked before and after).  So the router has also handled whatever this session sent
    before the query (one session's messages reach it in order)."""
    routers = session.info.routers_zid()
    assert routers, "the session has no router"
    replies = list(session.get(key, timeout=30))
    assert replies == [], [r.err.payload.to_string() if r.ok is None else r.ok.payload.to_bytes() for r in replies]
    assert session.info.routers_zid() == routers, "the session's router changed during the query"


@pytest.fixture(scope="module")
def deployment(tmp_path_factory, certs, bikes):
    """``IVM_CERTS=DIR ivm up -c secure.yaml --exit-when-done`` streams 20 frames of camera front, from
    the camera board camfront, through the router's access control; then the router and the memory
    run on (from the memory's file) for the tests."""
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    memories = [{"name": "main", "cameras": ["*"], "file": str(tmp / "main.npz"), "save_every": 1}]
    streamed = secure_config(tmp, None, port, memories=memories,
                             cameras=[{"name": "front", "source": str(bikes), "limit": FRAMES}],
                             settings={"preset": "paper", "memory_size": 100})
    data = yaml.safe_load(streamed.read_text())
    data["security"]["identities"]["encoder"] = "camfront"  # the encoder as a camera board: camera front only
    streamed.write_text(yaml.safe_dump(data))
    env = clean_env(IVM_CERTS=str(certs["ours"]))
    up = subprocess.run([*IVM, "up", "-c", str(streamed), "--exit-when-done", "--run-dir", str(tmp / "run1")],
                        env=env, capture_output=True, text=True, timeout=300)
    cfg = secure_config(tmp, certs["ours"], port, memories=memories, services=["memory"],
                        settings={"preset": "paper", "memory_size": 100})
    env.pop("IVM_CERTS")  # the second file names the folder itself
    serving = subprocess.Popen([*IVM, "up", "-c", str(cfg), "--run-dir", str(tmp / "run2")], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in serving.stdout:
        lines.append(line)
        if "all running" in line or "error" in line:
            break
    assert any("all running" in line for line in lines), "".join(lines)
    try:
        yield {"up": up, "cfg": cfg, "endpoint": f"tls/127.0.0.1:{port}", "certs": certs, "run": tmp / "run2",
               "keys": Keys(f"sec{os.getpid()}"), "deploy": load_deploy(cfg)}
    finally:
        serving.send_signal(signal.SIGINT)
        try:
            serving.wait(60)
        except subprocess.TimeoutExpired:
            serving.kill()


def state(deployment, identity: str = "operator") -> MemoryState:
    out = ivm("memory", "state", "-c", str(deployment["cfg"]), "--identity", identity, timeout=30)
    assert out.returncode == 0, out.stderr
    return MemoryState.model_validate_json(out.stdout.strip())


def test_ivm_certs_keeps_the_ca_key_apart_and_each_identity_in_its_own_folder(tmp_path):
    out = ivm("certs", str(tmp_path / "c"), "--board", "camfront", "--host", "10.1.2.3", "--host", "main.local")
    assert out.returncode == 0, out.stderr
    folder, ca_dir = tmp_path / "c", tmp_path / "c-ca"
    assert sorted(p.name for p in ca_dir.iterdir()) == ["ca.key", "ca.pem", "web-ca.key", "web-ca.pem"]
    assert stat.S_IMODE(ca_dir.stat().st_mode) == 0o700 and stat.S_IMODE((ca_dir / "ca.key").stat().st_mode) == 0o600
    assert not list(folder.glob("**/*ca.key"))  # no CA key anywhere in the deployment folder
    for name in ("router", "memory", "scorer", "encoder", "operator", "viewer", "camfront", "https"):
        assert sorted(p.name for p in (folder / name).iterdir()) == [f"{name}.key", f"{name}.pem"]
        assert stat.S_IMODE((folder / name).stat().st_mode) == 0o700
        assert stat.S_IMODE((folder / name / f"{name}.key").stat().st_mode) == 0o600
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    assert ca.public_bytes(serialization.Encoding.PEM) == (ca_dir / "ca.pem").read_bytes()
    router = x509.load_pem_x509_certificate((folder / "router" / "router.pem").read_bytes())
    cert = x509.load_pem_x509_certificate((folder / "camfront" / "camfront.pem").read_bytes())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "camfront"
    assert cert.issuer == ca.subject == router.issuer
    # only the router's certificate is for server use, and only it names addresses
    eku = {c: list(x.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) for c, x in
           (("router", router), ("camfront", cert))}
    assert eku == {"router": [ExtendedKeyUsageOID.SERVER_AUTH], "camfront": [ExtendedKeyUsageOID.CLIENT_AUTH]}
    with pytest.raises(x509.ExtensionNotFound):
        cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.1.2.3"}
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "main.local"}
    https = x509.load_pem_x509_certificate((folder / "https" / "https.pem").read_bytes())
    assert https.issuer != ca.subject  # the web view's own CA: its certificate is no Zenoh router's
    days = (cert.not_valid_after_utc - cert.not_valid_before_utc).days
    assert 390 <= days <= 400 and (ca.not_valid_after_utc - ca.not_valid_before_utc).days >= 3600
    # rotation: run again; the CA stays, the identities get new certificates
    before = (folder / "viewer" / "viewer.pem").read_bytes(), (folder / "ca.pem").read_bytes()
    assert ivm("certs", str(folder)).returncode == 0
    assert (folder / "ca.pem").read_bytes() == before[1]
    assert (folder / "viewer" / "viewer.pem").read_bytes() != before[0]
    bad = ivm("certs", str(folder), "--board", "no/slash")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "identity" in bad.stderr
    inside = ivm("certs", str(folder), "--ca-dir", str(folder / "keys"))
    assert inside.returncode == 2 and "inside the deployment folder" in inside.stderr
    (folder / "ca.key").write_text("a CA key left in the folder")
    left = ivm("certs", str(folder))
    assert left.returncode == 2 and "must not be in the deployment folder" in left.stderr


def test_a_secure_config_refuses_plain_endpoints_and_names_the_missing_folder(tmp_path):
    cfg = yaml.safe_load((ROOT / "deploy/secure/local.yaml").read_text())
    cfg["zenoh"]["connect"] = ["tcp/127.0.0.1:7447"]
    (tmp_path / "plain.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(ConfigError, match="tls/HOST:PORT endpoints only"):
        load_deploy(tmp_path / "plain.yaml", environ={})
    deploy = load_deploy(ROOT / "deploy/secure/local.yaml", environ={})
    with pytest.raises(ValueError, match="IVM_CERTS"):
        deploy_config(deploy, "memory")
    out = ivm("memory", "state", "--identity", "viewer")  # the plain default has no identities
    assert out.returncode == 2 and "only a secure deployment has identities" in out.stderr


def test_the_access_control_gives_a_camera_board_its_own_cameras_only():
    deploy = load_deploy(ROOT / "deploy/secure/robot/main-board.yaml", environ={})
    acl = access_control(deploy.security, Keys("rover1"))
    rules = {r["id"]: r for r in acl["rules"]}
    policy = {p["subjects"][0]: p["rules"] for p in acl["policies"]}
    assert acl["default_permission"] == "deny"
    puts = [k for rid in policy["identity-arm-board"] if rules[rid]["flows"] == ["ingress"]
            and "put" in rules[rid]["messages"] for k in rules[rid]["key_exprs"]]
    assert sorted(puts) == [f"ivm/rover1/camera/arm/{t}" for t in ("features", "image", "preview", "status")]
    board_queries = [k for rid in policy["identity-arm-board"] if rules[rid]["flows"] == ["ingress"]
                     and "query" in rules[rid]["messages"] for k in rules[rid]["key_exprs"]]
    assert board_queries == ["ivm/rover1/memory/*/last/arm"]  # where its stream stands, nothing else of the memory
    viewer_queries = [k for rid in policy["identity-viewer"] if "query" in rules[rid]["messages"]
                      and rules[rid]["flows"] == ["ingress"] for k in rules[rid]["key_exprs"]]
    assert sorted(viewer_queries) == ["ivm/rover1/memory/*/state", "ivm/rover1/scorer/*/top",
                                      "ivm/rover1/scorer/*/window"]
    assert "operator-in" in policy["identity-operator"] and "operator-in" not in policy["identity-viewer"]


def test_the_readme_table_of_who_may_do_what_is_the_routers_rules():
    """deploy/README.md's table is rendered from the rules the router of main-board.yaml uses, row by row."""
    deploy = load_deploy(ROOT / "deploy/secure/robot/main-board.yaml", environ={})
    keys = Keys(deploy.robot, deploy.prefix)
    readme = (ROOT / "deploy/README.md").read_text()
    shown = _shown_table(readme, "deploy/secure/robot/main-board.yaml")
    assert shown == access_table(deploy.security, keys)  # `ivm access -c FILE` renders it
    out = ivm("access", "-c", str(ROOT / "deploy/secure/robot/main-board.yaml"))
    assert out.returncode == 0 and out.stdout == shown, out.stderr
    rows = {r.split(" | ")[0].strip("| "): r.split(" | ")[1:] for r in shown.splitlines()[2:]}
    assert list(rows) == ["every identity", "memory", "scorer", "viewer", "operator", "front-board", "arm-board"]
    send = {who: cells[0] for who, cells in rows.items()}
    receive = {who: cells[1].rstrip(" |") for who, cells in rows.items()}
    assert send["every identity"] == "`declare_liveliness_subscriber` alive/**; `liveliness_query` alive/**"
    assert send["arm-board"] == ("`put` camera/arm/{features,image,preview,status}; `declare_queryable` "
                                 "camera/arm/status; `reply` camera/arm/status; `declare_subscriber` "
                                 "camera/arm/{image,raw,status}; `liveliness_token` alive/encoder/*/arm; "
                                 "`query` memory/*/last/arm")
    assert receive["arm-board"] == ("`put` camera/arm/{image,raw,status}; `query` camera/arm/status; `reply` "
                                    "memory/*/last/arm")
    assert "front" in send["front-board"] and "rear" in send["front-board"] and "arm" not in send["front-board"]
    assert send["viewer"] == ("`query` memory/*/state, scorer/*/{top,window}; `declare_subscriber` "
                              "camera/*/{event,preview,score,status}; `liveliness_token` "
                              "alive/foxglove/**, alive/web/**")
    assert "memory/**" not in send["viewer"] + receive["viewer"]
    assert send["operator"].startswith("`query` camera/*/status, memory/**, memory/*/state, scorer/**")
    assert send["memory"] == ("`declare_subscriber` camera/*/features; `put` camera/*/raw; `declare_queryable` "
                              "memory/**; `reply` memory/**; `liveliness_token` alive/memory/**")
    assert receive["memory"] == "`put` camera/*/features; `query` memory/**"
    assert send["scorer"] == ("`declare_subscriber` camera/*/raw; `put` camera/*/{event,score}; `declare_queryable` "
                              "scorer/**; `reply` scorer/**; `query` memory/*/recent; `liveliness_token` "
                              "alive/scorer/**")
    assert receive["scorer"] == "`put` camera/*/raw; `query` scorer/**; `reply` memory/*/recent"
    # a revoked identity: its own row, every message denied, and in no other rule's subjects
    revoked = access_table(deploy.security, keys, ["arm-board"]).splitlines()
    assert "| arm-board (revoked) | nothing: every message denied | nothing: every message denied |" in revoked
    assert not any(r.startswith("| arm-board |") for r in revoked)


def _shown_table(readme: str, file: str) -> str:
    """The table deploy/README.md shows for ``file`` (between its access-table marker and the next end marker)."""
    begin = f"<!-- access-table: {file} -->\n"
    start = readme.index(begin) + len(begin)
    return readme[start:readme.index("<!-- end access-table -->", start)]


def _table_rows(table: str) -> dict[str, tuple[str, str]]:
    """identity -> (may send, may receive) of a rendered table."""
    rows = {}
    for line in table.splitlines()[2:]:
        who, send, receive = line.strip("| ").split(" | ")
        rows[who] = (send, receive)
    return rows


def test_the_readme_tables_of_a_fleet_name_each_robots_own_identities_for_its_own_keys():
    """deploy/README.md (g) shows the rules of the secure fleet's robot and base routers, rendered as `ivm access`
    does; a robot's router grants only that robot's identities (and the base's router, its link), each under the
    robot's own keys; the base's grants each robot's router only that robot's keys (and the merges' snapshots)."""
    readme = (ROOT / "deploy/README.md").read_text()
    for file in ("deploy/fleet/secure/robot.yaml", "deploy/fleet/secure/base.yaml"):
        deploy = load_deploy(ROOT / file, environ={})
        shown = _shown_table(readme, file)
        assert shown == access_table(deploy.security, Keys(deploy.robot, deploy.prefix))
        out = ivm("access", "-c", str(ROOT / file))
        assert out.returncode == 0 and out.stdout == shown, out.stderr
    robot = _table_rows(_shown_table(readme, "deploy/fleet/secure/robot.yaml"))
    assert list(robot) == ["every identity", *(f"rover1.{r}" for r in ("memory", "scorer", "viewer", "operator",
                                                                        "encoder", "uplink")), "base.router"]
    for who, (send, _) in robot.items():  # keys without the root are rover1's own: only the merge is wider
        if who != "base.router":
            assert "ivm/" not in send.replace("ivm/*/memory/*/snapshot", ""), (who, send)
    assert "ivm/" not in robot["rover1.operator"][0] + robot["rover1.uplink"][0]  # this robot only
    base = _table_rows(_shown_table(readme, "deploy/fleet/secure/base.yaml"))
    assert {"base.base", "base.operator", "base.viewer", "rover1.router", "rover2.router"} <= set(base)
    assert not [w for w in base if w.startswith("rover") and not w.endswith(".router")]  # no robot's services
    for r, other in (("rover1", "rover2"), ("rover2", "rover1")):
        send, receive = base[f"{r}.router"]
        assert f"ivm/{r}/**" in send and f"ivm/{other}" not in send + receive
        assert send.replace("ivm/*/memory/*/snapshot", "").count("ivm/") == send.count(f"ivm/{r}/**")
    assert "ivm/*/memory/**" in base["base.operator"][0] and "ivm/*/memory" not in base["base.viewer"][0]


def test_a_fleet_router_grants_another_robots_identities_nothing():
    """The access control of rover2's router (the fleet's robot file, renamed) has no subject of rover1's
    certificates, and a router whose security.robot is not its robot is refused in one line."""
    deploy = load_deploy(ROOT / "deploy/fleet/secure/robot.yaml", environ={})
    sec = deploy.security.model_copy(update={"robot": "rover2"})
    sec = type(sec).model_validate({k: v for k, v in sec.model_dump().items()
                                    if k not in ("boards", "operators", "viewers")})  # rover2's defaults
    acl = access_control(sec, Keys("rover2", deploy.prefix))
    names = [n for s in acl["subjects"] for n in s["cert_common_names"]]
    assert names and all(n.startswith("rover2.") or n == "base.router" for n in names), names
    rules = {r["id"]: r for r in acl["rules"]}
    for policy in acl["policies"]:
        if policy["id"] != "policy-base.router":
            keys = [k for r in policy["rules"] for k in rules[r]["key_exprs"] if "ingress" in rules[r]["flows"]]
            assert all(k.startswith("ivm/rover2/") or k == "ivm/*/memory/*/snapshot" for k in keys), (policy, keys)
    with pytest.raises(ValueError, match="security.robot 'rover1': this router serves ivm/rover2/"):
        access_control(deploy.security, Keys("rover2", deploy.prefix))


def test_ivm_certs_gives_each_fleet_robot_its_own_identities_and_router_hosts(tmp_path):
    """``ivm certs --base base=base.local --robot rover1 --robot rover2=10.0.0.2``: each member's own set; each
    router names only its own hosts (a robot's key cannot pose as the base's router), for server and client use."""
    out = ivm("certs", str(tmp_path / "c"), "--base", "base=base.local", "--robot", "rover1", "--robot",
              "rover2=10.0.0.2")
    assert out.returncode == 0, out.stderr
    folders = sorted(p.name for p in (tmp_path / "c").iterdir() if p.is_dir())
    assert folders == sorted(["https", *(f"base.{r}" for r in ("router", "base", "operator", "viewer")),
                              *(f"rover{i}.{r}" for i in (1, 2) for r in ("router", "memory", "scorer", "encoder",
                                                                         "uplink", "operator", "viewer"))])

    def san(name: str) -> list[str]:
        cert = x509.load_pem_x509_certificate((tmp_path / "c" / name / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        try:
            return [str(v.value) for v in cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value]
        except x509.ExtensionNotFound:
            return []
    assert "base.local" in san("base.router") and "base.local" not in san("rover1.router") + san("rover2.router")
    assert "10.0.0.2" in san("rover2.router") and "10.0.0.2" not in san("rover1.router") + san("base.router")
    assert san("rover1.memory") == [] and san("base.operator") == []  # client use only: no address


def test_the_secure_robot_files_give_every_process_a_zenoh_config(tmp_path):
    """What each board's processes would open (not opened: the router would listen on 0.0.0.0)."""
    make_certs(tmp_path, boards=["front-board", "arm-board"], hosts=["main-board.local"])
    env = {"IVM_CERTS": str(tmp_path)}
    main = load_deploy(ROOT / "deploy/secure/robot/main-board.yaml", environ=env)
    camera = load_deploy(ROOT / "deploy/secure/robot/camera-board.yaml", environ=env)
    for deploy, roles in ((main, ("router", "memory", "scorer", "up", "client")), (camera, ("encoder", "up"))):
        for role in roles:
            assert isinstance(deploy_config(deploy, role, listen=deploy.router if role == "router" else None),
                              zenoh.Config)
    assert camera.security.identity("encoder") == "front-board"
    assert "front-board" in main.security.boards and main.router == ["tls/0.0.0.0:7447"]


def test_ivm_up_streams_through_the_access_control(deployment):
    """Every role at work: the encoder publishes, the memory steps, the scorer ranks, ivm up (viewer)
    sees the status, the scores and the scorer's top frames."""
    up = deployment["up"]
    assert up.returncode == 0, up.stdout + up.stderr
    assert f"every camera finished and was scored: front {FRAMES} frames" in up.stdout
    assert "front: most interesting frames 0 " in up.stdout
    assert state(deployment, "viewer").writes == FRAMES


def test_no_certificate_another_ca_or_plain_tcp_cannot_connect(deployment, certs):
    ep = deployment["endpoint"]
    refused_at_open(lambda: session_as(ep, certs["ours"], None))  # no client certificate
    refused_at_open(lambda: session_as(ep, certs["theirs"], "operator", ca=certs["ours"]))
    refused_at_open(lambda: session_as(ep, certs["theirs"], "operator"))  # their CA both ways
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([ep.replace("tls/", "tcp/")]))
    refused_at_open(lambda: zenoh.open(plain))
    with session_as(ep, certs["ours"], "viewer") as s:  # and ours opens
        assert from_json(get(s, deployment["keys"].memory("main", "state"))[0][1], MemoryState).writes == FRAMES


def test_viewer_reads_the_state_but_its_control_operations_are_refused(deployment, tmp_path):
    cfg = str(deployment["cfg"])
    for action, extra in (("reset", []), ("rates", ["--set-read-rate", "2"]), ("snapshot", [str(tmp_path / "s")]),
                          ("restore", [str(deployment["deploy"].memories[0].file)])):
        out = ivm("memory", action, *extra, "-c", cfg, "--identity", "viewer", timeout=30)
        assert out.returncode == 1, out.stdout + out.stderr
        [line] = out.stderr.strip().splitlines()
        assert f"memory {action} of 'main': refused" in line and "'viewer'" in line
    assert not (tmp_path / "s").exists()
    after = state(deployment, "viewer")
    assert after.writes == FRAMES and after.read_rate == 5.0


def test_a_camera_board_publishes_its_own_camera_only_and_cannot_reset(deployment, certs):
    keys, ep = deployment["keys"], deployment["endpoint"]
    log = deployment["run"] / "memory.log"
    before, logged = state(deployment), len(log.read_text().splitlines())

    def refusals() -> list[str]:
        return [x for x in log.read_text().splitlines()[logged:] if "refused a publication" in x]
    with session_as(ep, certs["ours"], "camfront") as s:
        s.put(keys.features("rear"), b"not features")  # another camera's key: dropped by the router
        s.put(keys.features("front"), b"not features")  # its own, after it: the memory refuses the bytes
        # the memory hears one session's publications in order: had the other camera's come through, it is
        # refused (and logged) before the board's own
        wait_for(lambda: any("/camera/front/features" in x for x in refusals()), 30,
                 "the memory's refusal of its own camera's bytes")
        refused_by_router(s, keys.memory("main", "reset"))
        refused_by_router(s, keys.memory("main", "state"))
    assert [x.split(" on ")[1].split(":")[0] for x in refusals()] == [keys.features("front")]
    out = ivm("memory", "reset", "-c", str(deployment["cfg"]), "--identity", "camfront", timeout=30)
    assert out.returncode == 1 and "refused" in out.stderr and "'camfront'" in out.stderr
    after = state(deployment)
    assert after.refused == before.refused + 1 and after.writes == before.writes == FRAMES
    assert after.cubes_in_use == before.cubes_in_use and after.last_write_time == before.last_write_time


def test_the_scorer_identity_recovers_recent_scores_but_cannot_reset(deployment, certs):
    """The scorer's session asks the memory its recent scores; the operator's, through the same router, reads
    its state; the scorer's reset and state queries end at the router, and the memory is as it was."""
    keys, ep = deployment["keys"], deployment["endpoint"]
    with session_as(ep, certs["ours"], "scorer") as s, session_as(ep, certs["ours"], "operator") as op:
        [(key, data)] = get(s, keys.memory("*", "recent"), timeout=10, all_replies=True)
        assert key == keys.memory("main", "recent") and from_json(data, RecentScores).memory == "main"
        [text] = answers(op, keys.memory("main", "state"))
        before = from_json(text, MemoryState)
        assert before.writes == FRAMES and before.cubes_in_use > 0
        refused_by_router(s, keys.memory("main", "reset"))
        refused_by_router(s, keys.memory("main", "state"))
        [text] = answers(op, keys.memory("main", "state"))
        after = from_json(text, MemoryState)
        assert after.model_dump(include=WRITTEN) == before.model_dump(include=WRITTEN)  # not reset, nothing written


def test_watch_takes_an_identity(deployment):
    cfg = str(deployment["cfg"])
    out = ivm("watch", "-c", cfg, "--identity", "viewer", "--seconds", "1", timeout=30)
    assert out.returncode == 0, out.stderr
    out = ivm("watch", "-c", cfg, "--identity", "nosuch", "--seconds", "1", timeout=30)
    assert out.returncode == 2 and "nosuch.pem is missing" in out.stderr
    out = ivm("watch", "-c", cfg, "--identity", "camfront", "--seconds", "1", timeout=30)
    assert out.returncode == 1 and "identity 'camfront' may not subscribe" in out.stderr


def test_a_board_holds_only_its_own_tokens_and_positions_and_the_operator_reads_its_status(deployment, certs):
    keys, ep = deployment["keys"], deployment["endpoint"]
    tokens: list[str] = []
    with session_as(ep, certs["ours"], "operator") as op, session_as(ep, certs["ours"], "camfront") as board, \
            session_as(ep, certs["ours"], "viewer") as viewer:
        # with history: a token that reaches the router before this subscriber's interest is reported too
        watch = op.liveliness().declare_subscriber(f"{keys.root}/alive/encoder/**",
                                                   lambda s: tokens.append(str(s.key_expr)), history=True)
        status = CameraStatus(camera="front", state="open", frames=3)
        board.declare_queryable(keys.status("front"), lambda q: q.reply(keys.status("front"), to_json(status)))
        own = [board.liveliness().declare_token(keys.alive("encoder", "test/front"))]
        wait_for(lambda: tokens, 10, "the board's own token at the operator")
        own += [board.liveliness().declare_token(k) for k in (keys.alive("encoder", "test/rear"),
                                                              keys.alive("encoder", "test"),
                                                              keys.alive("encoder", "again/front"))]
        # the router forwards one session's tokens in order: when the board's own last one is here, another
        # camera's token, or one of none, would be too
        wait_for(lambda: len(tokens) > 1, 10, "the board's own token after the others at the operator")
        assert tokens == [keys.alive("encoder", "test/front"), keys.alive("encoder", "again/front")], tokens
        [(key, data)] = get(board, keys.last("*", "front"), timeout=10, all_replies=True)
        assert key == keys.last("main", "front") and set(from_json(data, StreamPositions).last) <= {"front"}
        assert from_json(data, StreamPositions).last.get("front") == FRAMES - 1
        for other in (keys.last("*", "rear"), keys.last("*", "*"), keys.memory("*", "last")):
            assert list(board.get(other, timeout=5)) == []  # another camera's position, or every one: no reply
        [(_, data)] = get(op, keys.status("front"), timeout=10)
        assert from_json(data, CameraStatus).frames == 3  # the operator reaches the board's status queryable
        assert list(viewer.get(keys.status("front"), timeout=5)) == []  # the viewer does not
        for t in own:
            t.undeclare()
        watch.undeclare()


def test_operator_can_reset(deployment):
    out = ivm("memory", "reset", "-c", str(deployment["cfg"]), "--identity", "operator", timeout=30)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["writes"] == 0 and state(deployment, "viewer").writes == 0


def test_user_and_password_on_top_a_wrong_password_is_refused(tmp_path, certs):
    port = free_port()
    cfg = secure_config(tmp_path, certs["ours"], port, services=[])
    data = yaml.safe_load(cfg.read_text())
    data["security"]["passwords"] = True
    cfg.write_text(yaml.safe_dump(data))
    env = clean_env()
    router = subprocess.Popen([*IVM, "router", "-c", str(cfg)], env=env, stderr=subprocess.PIPE, text=True)
    try:
        line = router.stderr.readline()
        assert "routing on" in line and "user/password" in line, line
        ep = f"tls/127.0.0.1:{port}"
        password = (certs["ours"] / "viewer" / "viewer.password").read_text()
        refused_at_open(lambda: session_as(ep, certs["ours"], "viewer", user="viewer", password=password + "x"))
        refused_at_open(lambda: session_as(ep, certs["ours"], "viewer"))  # certificate but no password
        session_as(ep, certs["ours"], "viewer", user="viewer", password=password).close()
        with zenoh.open(deploy_config(load_deploy(cfg), "client", identity="operator")):
            pass  # what the clients build: the identity's certificate and password
    finally:
        router.terminate()
        router.wait(30)


def test_the_memory_refuses_control_operations_for_a_wildcard_robot_or_memory(tmp_path):
    """Without the router too: a control operation must name this robot and one memory."""
    port = free_port()
    robot = f"plain{os.getpid()}"
    cfg = {"robot": robot, "hub": None, "memories": [{"name": "main"}],
           "settings": {"preset": "paper", "memory_size": 10},
           "zenoh": {"connect": [], "listen": [f"tcp/127.0.0.1:{port}"]}}
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    mem = subprocess.Popen([*IVM, "memory", "-c", str(tmp_path / "p.yaml")], env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(5):
            if "serving main" in mem.stderr.readline():
                break
        keys = Keys(robot)
        rates = to_json(RatesRequest(read_rate=2.0))
        with zenoh.open(zenoh_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"]))) as s:
            with pytest.raises(RemoteError, match="not under"):
                get(s, "ivm/*/memory/main/rates", payload=rates, timeout=10)
            with pytest.raises(RemoteError, match="name one memory"):
                get(s, keys.memory("*", "rates"), payload=rates, timeout=10)
            assert from_json(get(s, keys.memory("main", "state"), timeout=10)[0][1], MemoryState).read_rate == 5.0
            assert from_json(get(s, keys.memory("main", "rates"), payload=rates, timeout=10)[0][1],
                             MemoryState).read_rate == 2.0  # named exactly, it is answered
    finally:
        mem.terminate()
        mem.wait(30)


def fake_router(certs: Path, identity: str, port: int):
    """A Zenoh router on ``port`` presenting ``identity``'s certificate (of our CA), with no access control:
    a stolen key serving as the router. Returns (session, what it heard)."""
    conf = zenoh.Config()
    own = {"certificate": str(certs / identity / f"{identity}.pem"), "private_key": str(certs / identity /
                                                                                         f"{identity}.key")}
    for key, value in {"mode": "router", "listen/endpoints": [f"tls/127.0.0.1:{port}"], "connect/endpoints": [],
                       "scouting/multicast/enabled": False,
                       "transport/link/tls": {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
                                              "listen_certificate": own["certificate"],
                                              "listen_private_key": own["private_key"]}}.items():
        conf.insert_json5(key, json.dumps(value))
    s = zenoh.open(conf)
    heard: list[str] = []
    remote = zenoh.Locality.REMOTE  # what others send it, not its own queries
    keep = [s.declare_queryable("**", lambda q: heard.append(f"query {q.key_expr}"), allowed_origin=remote),
            s.declare_subscriber("**", lambda x: heard.append(f"put {x.key_expr}"), allowed_origin=remote),
            s.liveliness().declare_subscriber("**", lambda x: heard.append(f"token {x.key_expr}"))]
    return s, heard, keep


def test_a_fake_router_with_any_other_certificate_is_refused_and_hears_nothing(tmp_path, certs):
    """A stolen key of any identity but the router's cannot serve: every client and service refuses it."""
    port = free_port()
    cfg = secure_config(tmp_path, certs["ours"], port, services=["memory"],
                        memories=[{"name": "main", "cameras": ["*"], "file": str(tmp_path / "m.npz")}],
                        settings={"preset": "paper", "memory_size": 10})
    data = yaml.safe_load(cfg.read_text())
    data["zenoh"]["wait_for_router_ms"] = 5000  # the memory service below gives up after 5 s, not 30
    cfg.write_text(yaml.safe_dump(data))
    deploy = load_deploy(cfg)
    for identity in ("camfront", "operator", "viewer", "memory", "scorer", "encoder"):
        fake, heard, _keep = fake_router(certs["ours"], identity, port)
        try:
            for who in ("operator", "viewer", "camfront", "memory"):  # what every process of ours opens
                refused_at_open(lambda w=who: zenoh.open(deploy_config(deploy, "client", identity=w)))
            if identity == "camfront":  # the command-line clients and a real memory service, against it
                out = ivm("memory", "state", "-c", str(cfg), "--identity", "operator", timeout=30)
                assert out.returncode == 1 and "cannot open the Zenoh session" in out.stderr, out.stderr
                env = clean_env()
                mem = subprocess.Popen([*IVM, "memory", "-c", str(cfg)], env=env, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.PIPE, text=True)

                def asked_nothing_until_it_gave_up(fake=fake, mem=mem) -> bool:
                    assert list(fake.get(Keys(deploy.robot).memory("main", "reset"), timeout=0.5)) == []
                    return mem.poll() is not None
                try:  # it waits connect/timeout_ms for a router it accepts, then exits
                    wait_for(asked_nothing_until_it_gave_up, 120, "the memory service giving up on the fake router")
                finally:
                    mem.terminate()
                    mem.wait(30)
                err = mem.stderr.read()
                assert "cannot open the Zenoh session" in err and "serving main" not in err, err
            assert heard == [], (identity, heard)
        finally:
            fake.close()
    fake, heard, _keep = fake_router(certs["ours"], "router", port)  # the router's own key is accepted
    try:
        with zenoh.open(deploy_config(deploy, "client", identity="viewer")) as s:
            s.put(Keys(deploy.robot).features("front"), b"x")
            wait_for(lambda: any("features" in h for h in heard), 10, "the viewer's put at the fake router")
    finally:
        fake.close()


def test_a_revoked_board_is_refused_once_the_router_reloads(tmp_path):
    """A board publishes and asks its position; revoked, and the router reloaded, its session (and a new one)
    is back on the router, beside the memory and another board that go on, and is refused: its query ends at
    the router, its features never reach the memory."""
    folder = tmp_path / "certs"
    make_certs(folder, boards=["camfront"])
    port = free_port()
    cfg = secure_config(tmp_path, folder, port, services=[])
    keys, ep = Keys(f"sec{os.getpid()}"), f"tls/127.0.0.1:{port}"
    env = clean_env()
    router = subprocess.Popen([*IVM, "router", "-c", str(cfg)], env=env, stderr=subprocess.PIPE, text=True)
    try:
        assert "revoked: none" in router.stderr.readline()
        got: list[bytes] = []
        with session_as(ep, folder, "memory") as memory, session_as(ep, folder, "camfront") as board:
            memory.declare_subscriber(keys.features("*"), lambda s: got.append(s.payload.to_bytes()))
            memory.declare_queryable(keys.last("main", "*"), lambda q: q.reply(
                keys.last("main", keys.last_of(str(q.key_expr))[1]), b'{"last": {}}'))
            front = board.declare_publisher(keys.features("front"))
            wait_for(lambda: front.matching_status.matching, 10, "the memory's subscription at the board")
            front.put(b"before")
            assert answers(board, keys.last("*", "front")) == [b'{"last": {}}']
            old = board.info.routers_zid()
            out = ivm("certs", str(folder), "--revoke", "camfront")
            assert out.returncode == 0 and "camfront" in (folder / "revoked.txt").read_text(), out.stderr
            router.send_signal(signal.SIGHUP)
            assert "reloading" in router.stderr.readline()
            line = router.stderr.readline()
            assert "routing on" in line and "revoked: camfront" in line, line
            # the reloaded router is a new session: both clients reconnect to it by themselves
            wait_for(lambda: all(s.info.routers_zid() not in ([], old) for s in (memory, board)), 30,
                     "the memory and the revoked board on the reloaded router")
            with session_as(ep, folder, "encoder") as other:  # another board, to the reconnected memory
                rear = other.declare_publisher(keys.features("rear"))
                wait_for(lambda: rear.matching_status.matching, 10, "the memory's subscription at the other board")
                wait_for(lambda: answers(other, keys.last("*", "rear")) == [b'{"last": {}}'], 10,
                         "the memory answering the other board")
                refused_by_router(board, keys.last("*", "front"))
                board.put(keys.features("front"), b"after")
                refused_by_router(board, keys.last("*", "front"))  # after the put: the router has dropped it
                with session_as(ep, folder, "camfront") as again:  # a new session of the board: the same
                    again.put(keys.features("front"), b"again")
                    refused_by_router(again, keys.last("*", "front"))
                # after both were handled: the router sends the memory what it let through in order
                rear.put(b"other")
                wait_for(lambda: b"other" in got, 10, "the other board's features at the memory")
                assert answers(other, keys.last("*", "rear")) == [b'{"last": {}}']
        assert got == [b"before", b"other"]
        before = (folder / "camfront" / "camfront.pem").read_bytes()
        out = ivm("certs", str(folder), "--board", "camfront")  # a rotation issues nothing to a revoked name
        assert out.returncode == 0 and "camfront" not in out.stdout.splitlines()[0].split("): ")[-1]
        assert (folder / "camfront" / "camfront.pem").read_bytes() == before
    finally:
        router.terminate()
        router.wait(30)
