"""``docker-compose.yml`` and the ``Dockerfile`` checked against the code, without Docker.

No Docker engine runs here, so the compose file is read with PyYAML, its variables are
interpolated the way Compose does (``${VAR:-default}``, ``${VAR:?error}``, ``$$``), and every
service's command is run through ``hsurf <command> --check``, which validates the options against
the scenario and exits 0 or 2. The rest checks what ``--check`` cannot see on its own: that the
services agree with each other (router endpoint, fleet, epoch, agent ids) and with the files in
the repository.
"""

from __future__ import annotations

import atexit
import functools
import json
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from common.config import load

yaml = pytest.importorskip("yaml", reason="PyYAML reads docker-compose.yml (the test extra)")

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
ENTRYPOINT = "hsurf"
# What the services get when the user follows the header comment (any number will do here).
ENV = {"HSURF_EPOCH": "1700000000"}
CHECK_TIMEOUT_S = 60.0
RESTART_POLICIES = re.compile(r"^(always|unless-stopped|on-failure(:[0-9]+)?)$")


# -- Compose's variable interpolation (the subset of the compose specification we rely on) -----

class InterpolationError(ValueError):
    """A ``${VAR:?error}`` whose variable is unset: ``docker compose`` refuses to start."""


_VAR = re.compile(
    r"\$(?:(?P<escaped>\$)"
    r"|(?P<named>[A-Za-z_][A-Za-z0-9_]*)"
    r"|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>[^}]*))?\})"
)


def interpolate(text: str, env: Mapping[str, str]) -> str:
    """``text`` with ``$VAR``, ``${VAR}``, ``${VAR:-d}``, ``${VAR-d}``, ``${VAR:?e}``,
    ``${VAR?e}``, ``${VAR:+r}``, ``${VAR+r}`` and ``$$`` replaced as Compose does."""

    def sub(mt: re.Match[str]) -> str:
        if mt.group("escaped"):
            return "$"
        name = mt.group("named") or mt.group("braced")
        op, arg = mt.group("op"), mt.group("arg") or ""
        value = env.get(name)
        # With a colon, set-but-empty counts as unset, as in the shell.
        present = value is not None and (value != "" or not (op or "").startswith(":"))
        text = value or ""
        if op in ("-", ":-"):
            return text if present else arg
        if op in ("?", ":?"):
            if not present:
                raise InterpolationError(f"required variable {name} is missing a value: {arg}")
            return text
        if op in ("+", ":+"):
            return arg if present else ""
        return text

    return _VAR.sub(sub, text)


def test_interpolation_follows_compose() -> None:
    env = {"A": "1", "E": ""}
    assert interpolate("$A ${A} ${B:-x} ${E:-y} ${E-z} $$A ${A:+r}", env) == "1 1 x y  $A r"
    assert interpolate("${A:?need A}", env) == "1"
    with pytest.raises(InterpolationError, match="need E"):
        interpolate("${E:?need E}", env)


# -- reading the files ---------------------------------------------------------------------------

def compose() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(data, dict) and isinstance(data.get("services"), dict), "no services"
    return data


def commands(env: Mapping[str, str] = ENV) -> dict[str, list[str]]:
    """Each service's arguments after the entrypoint, interpolated with ``env``."""
    out: dict[str, list[str]] = {}
    for name, svc in compose()["services"].items():
        cmd = svc.get("command")
        assert isinstance(cmd, list), f"{name}: command must be a list (exec form)"
        out[name] = [interpolate(str(a), env) for a in cmd]
    return out


def option(args: list[str], flag: str) -> list[str]:
    """Every value of ``flag`` in ``args`` (``--flag VALUE`` or ``--flag=VALUE``)."""
    vals = [a.split("=", 1)[1] for a in args if a.startswith(flag + "=")]
    vals += [args[i + 1] for i, a in enumerate(args[:-1]) if a == flag]
    return vals


def only(args: list[str], flag: str, service: str) -> str:
    vals = option(args, flag)
    assert len(vals) == 1, f"{service}: expected exactly one {flag}, got {vals}"
    return vals[0]


def by_kind(cmds: dict[str, list[str]], kind: str) -> dict[str, list[str]]:
    return {n: a for n, a in cmds.items() if a and a[0] == kind}


NODE_KINDS = ("emulator", "floater", "agent")
ACCESS_DIR = "/zenoh"  # where the access service writes and the others read (the zenoh volume)


def nodes_of(cmds: dict[str, list[str]]) -> dict[str, list[str]]:
    """The services that run a node of the swarm (not the router, not the one-shot access)."""
    return {n: a for n, a in cmds.items() if a and a[0] in NODE_KINDS}


def access_name(cmds: dict[str, list[str]]) -> str:
    found = by_kind(cmds, "access")
    assert len(found) == 1, f"expected one access service, got {sorted(found)}"
    return next(iter(found))


@functools.cache
def access_dir() -> Path:
    """The access service's command run for real, into a temporary folder instead of the
    volume: what every other service's --zenoh-config names."""
    out = Path(tempfile.mkdtemp(prefix="hsurf-compose-access-")) / "zenoh"
    atexit.register(shutil.rmtree, out.parent, True)  # passwords: not left behind
    args = commands()[access_name(commands())]
    args[args.index("--out") + 1] = str(out)
    p = subprocess.run([sys.executable, "-m", "hsurf.cli", *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=CHECK_TIMEOUT_S)
    assert p.returncode == 0, p.stderr
    return out


def local(args: list[str]) -> list[str]:
    """``args`` with the volume's paths pointing at :func:`access_dir`."""
    return [str(access_dir()) + a[len(ACCESS_DIR):] if a.startswith(ACCESS_DIR + "/") else a
            for a in args]


def router_name(cmds: dict[str, list[str]]) -> str:
    routers = by_kind(cmds, "router")
    assert len(routers) == 1, f"expected one router service, got {sorted(routers)}"
    return next(iter(routers))


def scenario_of(cmds: dict[str, list[str]]) -> Path:
    """The one scenario file every node service runs (positional, right after the kind)."""
    files = {a[1] for a in nodes_of(cmds).values()}
    assert len(files) == 1, f"the services run different scenarios: {sorted(files)}"
    return ROOT / files.pop()


def run_check(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hsurf.cli", *args, "--check"], cwd=ROOT,
                          capture_output=True, text=True, timeout=CHECK_TIMEOUT_S)


def dockerfile() -> list[tuple[str, str]]:
    """``(INSTRUCTION, arguments)`` of the Dockerfile, continuation lines joined."""
    out: list[tuple[str, str]] = []
    pending = ""
    for line in DOCKERFILE.read_text().splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        pending += line.rstrip()
        if pending.endswith("\\"):
            pending = pending[:-1] + " "
            continue
        instr, _, rest = pending.strip().partition(" ")
        out.append((instr.upper(), rest.strip()))
        pending = ""
    return out


SERVICES = sorted(compose()["services"])


# -- every command against the code --------------------------------------------------------------

@pytest.mark.parametrize("service", SERVICES)
def test_service_command_passes_check(service: str) -> None:
    args = commands()[service]
    p = run_check(local(args))
    assert p.returncode == 0, f"{service}: hsurf {' '.join(args)} --check -> {p.returncode}\n" \
                              f"{p.stdout}{p.stderr}"
    assert p.stdout.startswith(f"hsurf {args[0]}:"), p.stdout


@pytest.mark.parametrize(("change", "what"), [
    ({"--id": "9"}, "--id"),  # the scenario has agents 1..3
    ({"--connect": "router:7447"}, "--connect"),  # no protocol
    ({"--time-scale": "0"}, "--time-scale"),
    ({"--agents": "2"}, "--id"),  # agent3 in a 2-agent swarm
])
def test_broken_command_fails_check(change: dict[str, str], what: str) -> None:
    args = local(list(commands()["agent3"]))
    for flag, value in change.items():
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
    p = run_check(args)
    assert p.returncode == 2, f"hsurf {' '.join(args)} --check -> {p.returncode}\n{p.stdout}"
    assert what in p.stderr, p.stderr


def test_services_are_the_compose_topology() -> None:
    cmds = commands()
    kinds = sorted(a[0] for a in cmds.values())
    assert kinds.count("router") == 1 and kinds.count("emulator") == 1, kinds
    assert kinds.count("floater") == 1 and kinds.count("agent") >= 1, kinds
    assert kinds.count("access") == 1, kinds
    assert set(kinds) == {"access", "router", "emulator", "floater", "agent"}, kinds
    for name, svc in compose()["services"].items():
        assert svc.get("entrypoint") in (None, ENTRYPOINT, [ENTRYPOINT]), \
            f"{name}: overrides the image's entrypoint"


# -- the services agree with each other ----------------------------------------------------------

def test_clients_connect_to_the_router_by_service_name() -> None:
    cmds = commands()
    router = router_name(cmds)
    listen = option(cmds[router], "--listen")
    assert listen, "the router has no --listen"
    listen_ports = set()
    for ep in listen:
        m = re.fullmatch(r"tcp/0\.0\.0\.0:(\d+)", ep)
        assert m, f"router --listen {ep}: other containers reach only tcp/0.0.0.0:<port>"
        listen_ports.add(m.group(1))
    for name, args in nodes_of(cmds).items():
        eps = option(args, "--connect")
        assert eps, f"{name}: no --connect (the default is 127.0.0.1, not the router)"
        for ep in eps:
            m = re.fullmatch(r"tcp/([^:/]+):(\d+)", ep)
            assert m, f"{name}: --connect {ep} is not tcp/<host>:<port>"
            assert m.group(1) == router, f"{name}: --connect {ep} does not name {router!r}"
            assert m.group(2) in listen_ports, f"{name}: {ep}, the router listens on {listen}"
    svc = compose()["services"][router]
    published = {str(p).rsplit(":", 1)[-1].split("/")[0] for p in svc.get("ports", [])}
    assert listen_ports <= published, f"router ports {svc.get('ports')} do not expose {listen}"
    health = json.dumps(svc.get("healthcheck", {}).get("test", ""))
    assert all(p in health for p in listen_ports), f"healthcheck {health} probes another port"


def test_one_fleet_everywhere() -> None:
    raw = commands({"HSURF_EPOCH": "1"} | {"HSURF_FLEET": "other"})
    router = router_name(raw)
    fleets = {n: only(a, "--fleet", n) for n, a in raw.items() if n != router}
    assert set(fleets.values()) == {"other"}, f"HSURF_FLEET does not reach every service: {fleets}"
    default = {n: only(a, "--fleet", n) for n, a in commands().items() if n != router}
    assert len(set(default.values())) == 1, default
    assert set(default.values()) == {load(scenario_of(commands())).fleet}


def test_epoch_and_time_scale_are_shared_and_from_the_environment() -> None:
    cmds = commands({"HSURF_EPOCH": "1234.5", "HSURF_TIME_SCALE": "7"})
    nodes = nodes_of(cmds)
    assert {only(a, "--epoch", n) for n, a in nodes.items()} == {"1234.5"}
    assert {only(a, "--time-scale", n) for n, a in nodes.items()} == {"7"}
    assert {only(a, "--time-scale", n) for n, a in nodes_of(commands()).items()} == {"1"}
    # Without HSURF_EPOCH `docker compose up` must refuse, not start clocks that disagree.
    with pytest.raises(InterpolationError, match="HSURF_EPOCH"):
        commands({})
    assert "HSURF_EPOCH=$(($(date +%s)+15)) docker compose up" in COMPOSE.read_text()


def test_clock_is_shared_and_from_the_environment() -> None:
    for env, want in (({}, "scaled"), ({"HSURF_CLOCK": "lockstep"}, "lockstep")):
        cmds = commands({**ENV, **env})
        nodes = nodes_of(cmds)
        assert {only(a, "--clock", n) for n, a in nodes.items()} == {want}
    lockstep = commands({**ENV, "HSURF_CLOCK": "lockstep"})
    for name in ("emulator", "agent1"):
        p = run_check(local(lockstep[name]))
        assert p.returncode == 0, p.stderr
        assert "lockstep virtual time" in p.stdout, p.stdout
    assert "HSURF_CLOCK" in COMPOSE.read_text() and "lockstep" in COMPOSE.read_text()


def test_agent_ids_are_one_to_n_and_match_the_scenario() -> None:
    cmds = commands()
    agents = by_kind(cmds, "agent")
    ids = {n: int(only(a, "--id", n)) for n, a in agents.items()}
    assert sorted(ids.values()) == list(range(1, len(ids) + 1)), f"ids with gaps: {ids}"
    for name, i in ids.items():
        assert name == f"agent{i}", f"service {name} runs --id {i}"
    cfg = load(scenario_of(cmds))
    assert cfg.agents == len(ids), f"{scenario_of(cmds).name} has agents = {cfg.agents}, " \
                                   f"docker-compose.yml {len(ids)} agent services"
    for args in nodes_of(cmds).values():  # no node overrides the count behind the file's back
        assert not option(args, "--agents"), args
    # The access service makes exactly these agents' users.
    assert only(cmds[access_name(cmds)], "--agents", "access") == str(len(ids))


def test_every_service_depends_on_the_router() -> None:
    services = compose()["services"]
    router, access = router_name(commands()), access_name(commands())
    for name, svc in services.items():
        if name == access:
            assert "depends_on" not in svc, "the access service depends on nothing"
            continue
        if name == router:  # it reads the ACL and the passwords the access service wrote
            assert svc["depends_on"] == {access: {"condition":
                                                  "service_completed_successfully"}}
            continue
        dep = svc.get("depends_on")
        assert dep is not None and router in dep, f"{name}: depends_on {dep!r}"
        if isinstance(dep, dict) and dep[router].get("condition") == "service_healthy":
            assert "healthcheck" in services[router], "service_healthy needs a router healthcheck"


def test_shared_settings_restart_and_image() -> None:
    text = COMPOSE.read_text()
    assert re.search(r"^x-hsurf: &hsurf$", text, re.M), "no x-hsurf: &hsurf anchor"
    services = compose()["services"]
    for name, svc in services.items():
        if name == access_name(commands()):  # one-shot: it writes the credentials and exits
            assert svc.get("restart") == "no", f"{name}: restart policy"
            continue
        assert RESTART_POLICIES.match(str(svc.get("restart", ""))), f"{name}: restart policy"
    assert len({json.dumps([s.get("image"), s.get("build")]) for s in services.values()}) == 1, \
        "every service runs the same image"


# -- the Dockerfile and the files the compose file names -----------------------------------------

def test_dockerfile_installs_the_package_with_hsurf_entrypoint() -> None:
    steps = dockerfile()
    assert steps[0] == ("FROM", "python:3.11-slim"), steps[0]
    entry = [json.loads(a) for i, a in steps if i == "ENTRYPOINT"]
    assert entry == [[ENTRYPOINT]], entry
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts.get(ENTRYPOINT) == "hsurf.cli:main", scripts
    runs = [a for i, a in steps if i == "RUN"]
    assert any(re.search(r"\bpip install \.(\s|$)", r) for r in runs), runs
    install = next(n for n, (i, a) in enumerate(steps) if i == "RUN" and "pip install ." in a)
    copied = set()
    for n, (instr, args) in enumerate(steps):
        if instr != "COPY":
            continue
        *sources, _dest = args.split()
        for src in sources:
            assert (ROOT / src).exists(), f"COPY {src}: not in the repository"
            if n < install:
                copied.add(src.rstrip("/"))
    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"]["find"]["include"]
    for pattern in include:
        pkg = pattern.rstrip("*")
        assert pkg in copied or "." in copied, f"package {pkg} is not copied before pip install"
    assert {"pyproject.toml", "README.md"} <= copied, copied


def test_compose_names_files_that_exist() -> None:
    copied = {a.split()[0].rstrip("/") for i, a in dockerfile() if i == "COPY"}
    for name, svc in compose()["services"].items():
        build = svc.get("build", {})
        context = ROOT / (build if isinstance(build, str) else build.get("context", "."))
        assert context.resolve() == ROOT, f"{name}: build context {context}"
        if isinstance(build, dict):
            assert (context / build.get("dockerfile", "Dockerfile")).is_file()
        for arg in commands()[name]:
            if re.search(r"\.(toml|json)$", arg) and not arg.startswith(ACCESS_DIR + "/"):
                assert (ROOT / arg).is_file(), f"{name}: {arg} is not in the repository"
                top = Path(arg).parts[0]
                assert top in copied or "." in copied, f"{name}: {arg} is not in the image"


# -- authentication and access control (the access service, hsurf/access.py) -------------------

def test_every_process_authenticates_with_its_own_credentials() -> None:
    cmds = commands()
    services = compose()["services"]
    access = access_name(cmds)
    args = cmds[access]
    assert args[:2] == ["access", "--sim"], args  # the emulator user, nodes without drivers
    assert only(args, "--out", access) == ACCESS_DIR
    router = router_name(cmds)
    assert only(cmds[router], "--zenoh-config", router) == f"{ACCESS_DIR}/router.json"
    assert only(args, "--listen", access) == only(cmds[router], "--listen", router)
    for name, a in nodes_of(cmds).items():  # each process is its own user
        assert only(a, "--zenoh-config", name) == f"{ACCESS_DIR}/{name}.json", name
    for name, svc in services.items():
        vols = svc.get("volumes", [])
        want = f"zenoh:{ACCESS_DIR}" + ("" if name == access else ":ro")
        assert want in vols, f"{name}: volumes {vols}, expected {want}"
    assert "zenoh" in compose().get("volumes", {}), "the zenoh volume is not declared"
    # The image's /zenoh belongs to the unprivileged user (a new named volume copies it).
    runs = " ".join(a for i, a in dockerfile() if i == "RUN")
    assert re.search(r"mkdir -m 0700 /zenoh && chown hsurf:hsurf /zenoh", runs), runs
    users = [i for i, a in dockerfile() if i == "USER"]
    assert users, "the image runs as root"


def test_the_generated_acl_is_default_deny_with_a_user_per_service() -> None:
    files = access_dir()
    router = json.loads((files / "router.json").read_text())
    acl = router["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    subjects = {s["id"] for s in acl["subjects"]}
    assert set(nodes_of(commands())) <= subjects
    assert {"operator", "viewer", "recorder"} <= subjects  # what a dashboard on the host uses
    for f in files.iterdir():
        assert f.stat().st_mode & 0o077 == 0, f"{f} is readable by others"
    fleet = only(commands()[access_name(commands())], "--fleet", "access")
    puts = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["id"].endswith("/put")}
    assert "viewer/put" not in puts and puts["operator/put"] == [f"hsurf/{fleet}/operator/command"]
    assert all("/agent2/" not in k for k in puts["agent1/put"])
