"""Configuration and input hardening of the controller.

- every configuration error names the key, the value and what is allowed (one broken value per
  section), and ``python -m firmware_py run`` refuses an invalid configuration with one line and
  a non-zero exit before it touches a bus;
- only the frames the DBC lists as received by SUSP change the controller's state: every other
  ID (and remote frames, 29-bit frames with a received ID's number) leaves outputs and state
  bit-identical to not sending them;
- nothing from the bus or a log is evaluated, unpickled, imported or used as a path (a static
  scan of the product code and dynamic checks with hostile payloads).
"""
from __future__ import annotations

import ast
import math
import pickle
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_protect

from firmware_py.codec import IMU_ACCEL, IMU_RATE, STRUT_POS, load_database, received_frame_ids
from firmware_py.config import ConfigError, load_config
from firmware_py.runtime import ControllerCore
from firmware_py.scheduler import FrameTrigger
from firmware_py.types import ControllerState
from test_runtime_support import PERIOD_S, SensorStream

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ROOT / "firmware_py"
CONFIG = load_config()


# ------------------------------------------------------------------------------------------------
# configuration errors
# ------------------------------------------------------------------------------------------------
BROKEN = [
    # (section.key path, value, fragments the message must contain besides key and value)
    (("vehicle", "mass_body_kg"), 5.0, ["[100.0, 100000.0]"]),
    (("suspension", "tire_stiffness_N_per_m"), -1.0, ["[10000.0, 100000000.0]"]),
    (("damper", "fail_safe_current_A"), 9.0, ["[0.0, 4.095]"]),
    (("controller", "default_mode"), "sport", ["safe, sky-cg, sky-ra"]),
    (("supervision", "timeout_cycles"), 0, ["[1, 100]"]),
    (("supervision", "timeout_cycles"), 2.5, ["integer"]),
    (("runtime", "period_s"), math.inf, ["finite"]),
    (("bus", "interface"), "no-such-adapter", ["socketcan", "pcan", "kvaser", "udp_multicast"]),
    (("logging", "rotate_count"), 0, ["[1, 10000]"]),
    (("plant", "step_hz"), 10.0, ["[500.0, 100000.0]"]),
    (("vehicle", "imu_position_m"), [0.0, 0.0], ["exactly 3 elements"]),
    (("runtime", "gc_freeze"), "yes", ["true or false"]),
]


def _nested(path, value):
    out = value
    for part in reversed(path):
        out = {part: out}
    return out


@pytest.mark.parametrize("path, value, fragments", BROKEN, ids=[".".join(b[0]) for b in BROKEN])
def test_config_error_names_key_value_and_allowed(path, value, fragments):
    with pytest.raises(ConfigError) as err:
        load_config(overrides=_nested(path, value))
    text = str(err.value)
    assert err.value.key == ".".join(path) and ".".join(path) in text and repr(value) in text
    for fragment in fragments:
        assert fragment in text


def test_config_error_in_geometry_section_names_its_key():
    from firmware_py.config import default_config_text  # noqa: PLC0415
    import tomllib  # noqa: PLC0415
    geometry = tomllib.loads(default_config_text())["geometry"]
    axle = next(k for k, v in geometry.items() if isinstance(v, dict))
    key = next(k for k, v in geometry[axle].items() if isinstance(v, list))
    with pytest.raises(ConfigError) as err:
        load_config(overrides={"geometry": {axle: {key: "not a point"}}})
    assert err.value.key.startswith(f"geometry.{axle}.{key}") and "'not a point'" in str(err.value)


def test_cross_section_error_names_the_changed_key():
    """Changing [vehicle] so that it no longer matches [geometry] is refused; the message must name
    the vehicle key, not only the geometry point it is compared with."""
    with pytest.raises(ConfigError) as err:
        load_config(overrides={"vehicle": {"cg_to_front_axle_m": CONFIG.vehicle.cg_to_front_axle_m / 2}})
    assert "vehicle.cg_to_front_axle_m" in str(err.value)


def test_unknown_key_and_section_are_refused():
    with pytest.raises(ConfigError, match=r"supervision\.timeout_cycle .*unknown key"):
        load_config(overrides={"supervision": {"timeout_cycle": 3}})
    with pytest.raises(ConfigError, match=r"supervisor = .*unknown"):
        load_config(overrides={"supervisor": {"timeout_cycles": 3}})


@pytest.mark.parametrize("text, fragment", [
    ("[supervision]\ntimeout_cycles = 0\n", "supervision.timeout_cycles = 0: allowed range is [1, 100]"),
    ("[supervision\n", "not valid TOML"),
    ("[damper]\ncurrent_A = [0.0, 2.0, 1.0, 3.0, 3.5, 4.0]\n", "damper.current_A"),
    ("[bus]\nbitrate = \"fast\"\n", "bus.bitrate = 'fast': must be an integer"),
])
def test_runtime_refuses_invalid_configuration(tmp_path, text, fragment):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text, "utf-8")
    proc = subprocess.run([sys.executable, "-m", "firmware_py", "run", "--config", str(cfg),
                           "--interface", "virtual", "--duration", "0.1"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and fragment in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_runtime_refuses_unreadable_configuration(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "firmware_py", "run", "--config",
                           str(tmp_path / "missing.toml"), "--interface", "virtual"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode != 0 and "cannot be read" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------------------------------------
# only received frames change the state
# ------------------------------------------------------------------------------------------------
def _foreign_frames(rng: np.random.Generator):
    """Every 11-bit ID SUSP does not receive, with random and with E2E-valid payloads; the received
    IDs as 29-bit frames, as remote frames and as CAN FD-sized payloads of other IDs."""
    received = received_frame_ids()
    out = []
    for fid in range(0x800):
        if fid in received:
            continue
        payload = bytearray(rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
        if fid % 2:
            e2e_p01_protect(payload, fid, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=True)
        out.append(dict(frame_id=fid, data=bytes(payload)))
    for fid in sorted(received):
        out.append(dict(frame_id=fid, data=bytes(8), is_extended=True))
        out.append(dict(frame_id=fid | 0x1000000, data=bytes(8), is_extended=True))
        out.append(dict(frame_id=fid, data=b"", is_remote=True))
    out += [dict(frame_id=0x7FF, data=bytes(rng.integers(0, 256, 64, dtype=np.uint8).tobytes()))]
    order = rng.permutation(len(out))
    return [out[i] for i in order]


@pytest.mark.parametrize("via_trigger", [False, True])
def test_only_received_frames_change_state(via_trigger):
    rng = np.random.default_rng(7)
    foreign = _foreign_frames(rng)
    cores = [ControllerCore(CONFIG), ControllerCore(CONFIG)]
    triggers = [FrameTrigger(c, PERIOD_S) for c in cores]
    streams = [SensorStream(seed=11), SensorStream(seed=11)]
    outputs = ([], [])
    n_cycles = 300
    per_cycle = math.ceil(len(foreign) / (n_cycles - 20))
    for k in range(n_cycles):
        if 120 <= k < 180:      # a sensor dropout in the middle: SAFE and recovery happen too
            for s in streams:
                s.drop = {"IMU_RATE"}
        else:
            for s in streams:
                s.drop = set()
        for i, (core, trigger, stream) in enumerate(zip(cores, triggers, streams)):
            frames = stream.frames(k)
            if via_trigger:
                for fid, data, t in frames:
                    outputs[i].extend(trigger.feed(fid, data, t))
                if i == 1:
                    chunk = foreign[k * per_cycle:(k + 1) * per_cycle]
                    for j, f in enumerate(chunk):
                        t = k * PERIOD_S + 0.004 + j * 1e-5
                        outputs[i].extend(trigger.feed(f["frame_id"], f["data"], t,
                                                       is_extended=f.get("is_extended", False),
                                                       is_remote=f.get("is_remote", False)))
                outputs[i].extend(trigger.advance_to((k + 1) * PERIOD_S))
            else:
                for fid, data, t in frames:
                    core.on_frame(fid, data, t)
                if i == 1:
                    for f in foreign[k * per_cycle:(k + 1) * per_cycle]:
                        core.on_frame(f["frame_id"], f["data"], k * PERIOD_S + 0.004,
                                      is_extended=f.get("is_extended", False),
                                      is_remote=f.get("is_remote", False))
                outputs[i].append(((k + 1) * PERIOD_S, core.cycle((k + 1) * PERIOD_S)))
    plain, flooded = cores
    assert sum(flooded.stats.ignored_ids.values()) + flooded.stats.extended_frames \
        + flooded.stats.remote_frames == len(foreign)
    assert outputs[0] == outputs[1]
    assert [(t.t_s, t.from_state, t.to_state) for t in plain.transitions] == \
        [(t.t_s, t.from_state, t.to_state) for t in flooded.transitions]
    states = {t.to_state for t in plain.transitions}
    assert {ControllerState.ACTIVE, ControllerState.SAFE} <= states   # the run exercised both


def test_stale_frames_time_out_whatever_their_timestamp():
    """The last frame of each essential ID carries a broken timestamp (NaN, +inf, far future):
    once the sender is silent the controller must still go SAFE within the timeout."""
    for bad_t in (math.nan, math.inf, 1e12):
        core = ControllerCore(CONFIG)
        stream = SensorStream(seed=5)
        k = 0
        for k in range(60):
            for fid, data, t in stream.frames(k):
                core.on_frame(fid, data, t)
            core.cycle((k + 1) * PERIOD_S)
        assert core.state == ControllerState.ACTIVE
        k += 1
        for fid, data, _ in stream.frames(k):
            core.on_frame(fid, data, bad_t)
        timeout_cycles = CONFIG.supervision.timeout_cycles
        for j in range(timeout_cycles + 1):
            core.cycle((k + 1 + j) * PERIOD_S)
        assert core.state == ControllerState.SAFE, (bad_t, [tr.cause for tr in core.transitions])


# ------------------------------------------------------------------------------------------------
# nothing from the bus is evaluated, unpickled or used as a path
# ------------------------------------------------------------------------------------------------
FORBIDDEN_MODULES = {"pickle", "cPickle", "marshal", "shelve", "dill", "cloudpickle", "yaml", "jsonpickle"}
FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__", "execfile", "input"}
# The one reviewed exec: codec.MessageCodec compiles decode/encode functions generated from the DBC
# (signal layouts, names that cantools restricts to C identifiers) at load time; no frame data is
# part of the generated source (checked dynamically below).
REVIEWED_EXEC = {("codec.py", "exec"), ("codec.py", "compile")}
# Module names for import_module: literals, or a lookup in a module-level table of literals.
RECEIVE_PATH = ("runtime.py", "supervision.py", "state_machine.py", "stats.py", "status.py",
                "scheduler.py", "codec.py", "damper.py", "types.py", "control",
                "kinematics/rollaxis.py")
FILE_CALLS = {"open", "Path", "read_text", "read_bytes", "write_text", "write_bytes", "unlink",
              "rmtree", "remove", "rename", "replace", "mkdir", "makedirs", "chdir", "system",
              "popen", "Popen", "run", "call", "check_output", "load", "loads"}


def _product_files():
    return sorted(p for p in PRODUCT.rglob("*.py"))


def _call_name(node: ast.Call) -> str:
    f = node.func
    if isinstance(f, ast.Name):
        return f.id
    if isinstance(f, ast.Attribute):
        return f.attr
    return ""


def test_static_no_eval_pickle_or_dynamic_import_of_data():
    problems = []
    for path in _product_files():
        rel = path.relative_to(PRODUCT).as_posix()
        tree = ast.parse(path.read_text("utf-8"), str(path))
        tables = {t.id for node in tree.body if isinstance(node, ast.Assign)
                  for t in node.targets if isinstance(t, ast.Name)}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                for name in names:
                    if name.split(".")[0] in FORBIDDEN_MODULES:
                        problems.append(f"{rel}:{node.lineno} imports {name}")
            elif isinstance(node, ast.Call):
                name = _call_name(node)
                if name in FORBIDDEN_CALLS and isinstance(node.func, ast.Name) \
                        and (path.name, name) not in REVIEWED_EXEC:
                    problems.append(f"{rel}:{node.lineno} calls {name}()")
                if name == "import_module":
                    arg = node.args[0] if node.args else None
                    ok = isinstance(arg, ast.Constant) or (
                        isinstance(arg, ast.Subscript) and isinstance(arg.value, ast.Subscript)
                        and isinstance(arg.value.value, ast.Name) and arg.value.value.id in tables)
                    if not ok:
                        problems.append(f"{rel}:{node.lineno} import_module of a computed name")
                if name == "load" and isinstance(node.func, ast.Attribute) \
                        and getattr(node.func.value, "id", "") in ("np", "numpy"):
                    if not any(k.arg == "allow_pickle" and isinstance(k.value, ast.Constant)
                               and k.value.value is False for k in node.keywords):
                        problems.append(f"{rel}:{node.lineno} np.load without allow_pickle=False")
    assert problems == []


def test_static_receive_path_does_no_file_or_process_io():
    """The modules a frame passes through (decode, supervision, state machine, control law) open no
    files and start no processes, so no decoded value can ever become a path or a command."""
    problems = []
    for path in _product_files():
        rel = path.relative_to(PRODUCT).as_posix()
        if not any(rel == p or rel.startswith(p + "/") for p in RECEIVE_PATH):
            continue
        tree = ast.parse(path.read_text("utf-8"), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and _call_name(node) in FILE_CALLS - {"run", "load", "loads", "replace"}:
                problems.append(f"{rel}:{node.lineno} {_call_name(node)}()")
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                if any(n.split(".")[0] in ("subprocess", "shutil", "socket") for n in names):
                    problems.append(f"{rel}:{node.lineno} imports {names}")
    assert problems == []


class _Tripwire:
    """Unpickling this would call _trip; evaluating its text would raise NameError-free side effects."""
    fired = []

    def __reduce__(self):
        return (_trip, ("unpickled",))


def _trip(why):
    _Tripwire.fired.append(why)
    return why


def _hostile_payloads(tmp_path: Path) -> list[bytes]:
    marker = tmp_path / "created_by_payload"
    texts = [f"__import__('pathlib').Path({str(marker)!r}).touch()".encode(),
             str(marker).encode(), b"../../etc/passwd", b"!!python/object/apply:os.system ['true']"]
    blobs = [pickle.dumps(_Tripwire(), protocol=p) for p in range(pickle.HIGHEST_PROTOCOL + 1)]
    out = []
    for blob in texts + blobs:
        out += [blob[i:i + 8].ljust(8, b"\0") for i in range(0, len(blob), 8)]
    return out


def test_dynamic_hostile_payloads_on_every_id(tmp_path):
    _Tripwire.fired.clear()
    before = set(sys.modules)
    core = ControllerCore(CONFIG)
    trigger = FrameTrigger(core, PERIOD_S)
    payloads = _hostile_payloads(tmp_path)
    ids = sorted(received_frame_ids()) + [0x000, 0x7FF, 0x200, 0x210]
    t = 0.0
    for data in payloads:
        for fid in ids:
            t += 1e-4
            trigger.feed(fid, data, t)
    trigger.advance_to(t + 0.1)
    assert _Tripwire.fired == []
    assert not (tmp_path / "created_by_payload").exists()
    assert {m for m in set(sys.modules) - before if not m.startswith(("hypothesis", "_pytest"))} == set()


def test_dynamic_hostile_log_through_replay(tmp_path):
    """A candump log whose frames carry code, paths and pickles is replayed like any other log."""
    _Tripwire.fired.clear()
    log = tmp_path / "hostile.log"
    writer = can.Logger(str(log))
    t = 0.0
    for data in _hostile_payloads(tmp_path):
        for fid in (STRUT_POS, IMU_ACCEL, IMU_RATE, 0x7FF):
            t += 0.001
            writer.on_message_received(can.Message(arbitration_id=fid, data=data, timestamp=t,
                                                   is_extended_id=False, channel="vcan0"))
    writer.stop()
    out = tmp_path / "out.log"
    proc = subprocess.run([sys.executable, "-m", "firmware_py", "replay", str(log), "-o", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not (tmp_path / "created_by_payload").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hostile.log", "out.log"]
    assert _Tripwire.fired == []


def test_generated_codec_source_comes_from_the_dbc_only():
    """The reviewed exec in codec.py compiles source generated from the DBC: every embedded name
    is a Python identifier, and the source does not change after frames were decoded."""
    import firmware_py.codec as codec  # noqa: PLC0415
    if not hasattr(codec, "MessageCodec"):
        pytest.skip("codec.py has no generated codecs in this checkout")
    db = load_database()
    for message in db.messages:
        assert all(s.name.isidentifier() for s in message.signals)
        mc = codec.MessageCodec(message)
        before = mc.source
        for data in _hostile_payloads(Path("/nonexistent")):
            try:
                mc.decode(data)
            except Exception:  # noqa: BLE001 - only the source matters here
                pass
        assert mc.source == before


# ------------------------------------------------------------------------------------------------
# import structure
# ------------------------------------------------------------------------------------------------
# Lazy (function-level) imports that close a cycle on purpose, each with its reason.
KNOWN_LAZY_CYCLES = [
    # geometry validates an axle with the linkage solver, which takes geometry's dataclasses
    {"firmware_py.kinematics.geometry", "firmware_py.kinematics.linkage"},
]


def _product_import_graph() -> dict[str, set[str]]:
    """Module -> the product modules it imports anywhere in its body (lazy imports included)."""
    modules = {}
    for path in PRODUCT.rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text("utf-8"))):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    kept = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(kept + ([node.module] if node.module else []))
                for a in node.names:
                    targets.add(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base)
        graph[name] = {r for t in targets if (r := resolve(t)) is not None and r != name}
    return graph


def _import_cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, cycles = {}, {}, set(), [], []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = set()
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.add(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        cycles.append(component)
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return cycles


def test_import_cycle_finder_finds_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _import_cycles(graph) == [{"a", "b", "c"}]


def test_no_import_cycles_in_the_product():
    """config and kinematics share the schema vocabulary (ConfigError, spec) through a leaf
    module instead of importing each other."""
    graph = _product_import_graph()
    assert graph["firmware_py.schema"] == set()
    assert "firmware_py.config" not in graph["firmware_py.kinematics.geometry"]
    assert sorted(map(sorted, _import_cycles(graph))) == sorted(map(sorted, KNOWN_LAZY_CYCLES))
