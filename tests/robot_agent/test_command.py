"""The command backend with real subprocesses: small Python programs written by the tests.

``motion.py`` (below) is the user's program: it integrates a known constant body twist and
writes it as the odometry the backend reads (TUM poses, a body-velocity CSV or a ROS 2 bag of
``nav_msgs/Odometry``), optionally with seeded noise, and dumps what it received (argv,
environment, parameter files) so the tests can check the hand-over. Other scripts misbehave on
purpose: they fail, hang, write garbage.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from perception.akf import AKF_PRESETS, run_akf
from perception.metrics import compute_metrics
from perception.odometry import observations_on_clock
from perception.params import ParamSpace, ParamSpec
from robot_agent.command import (
    TAIL_BYTES,
    CommandBackend,
    ExecutionFailed,
    ground_truth_source,
    to_yaml,
)
from tests.support import process_alive
from tuner.registry import FilterSettings, SystemSpec

PY = sys.executable
START = 1_700_000_000.0  # Unix time, as a real recording carries

MOTION = r'''
"""Write a constant body twist as odometry (or ground truth) in one of the formats."""
import argparse, json, math, os, random, sys
from pathlib import Path

ap = argparse.ArgumentParser()
ap.add_argument("--out", required=True)
ap.add_argument("--format", default="tum",
                choices=["tum", "csv", "bag", "mcap", "euroc", "posebag"])
ap.add_argument("--name", default="odometry")
ap.add_argument("--state", default="planar")
ap.add_argument("--rate", type=float, default=50.0)
ap.add_argument("--duration", type=float, default=3.0)
ap.add_argument("--start", type=float, default=1_700_000_000.0)
ap.add_argument("--noise", type=float, default=0.0)
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--params")
ap.add_argument("--dump")
ap.add_argument("rest", nargs="*")
a = ap.parse_args()

if a.dump:
    Path(a.dump).write_text(json.dumps({
        "argv": sys.argv[1:],
        "env": {k: v for k, v in os.environ.items() if k.startswith("APETUNE_")},
        "params_json": json.loads(Path(a.params).read_text()) if a.params else None,
        "params_yaml": Path(os.environ["APETUNE_PARAMS_YAML"]).read_text(),
        "cwd": os.getcwd(),
    }))

TWIST = {"planar": (0.4, 0.1, 0.0, 0.0, 0.0, 0.5), "twist6": (0.4, 0.1, 0.05, 0.1, -0.1, 0.5)}
v, w = TWIST[a.state][:3], TWIST[a.state][3:]

def qmul(p, q):
    px, py, pz, pw = p; qx, qy, qz, qw = q
    return (pw*qx + px*qw + py*qz - pz*qy, pw*qy - px*qz + py*qw + pz*qx,
            pw*qz + px*qy - py*qx + pz*qw, pw*qw - px*qx - py*qy - pz*qz)

def rotate(q, x):
    qc = (-q[0], -q[1], -q[2], q[3])
    return qmul(qmul(q, (*x, 0.0)), qc)[:3]

# Integrate the twist at 2 kHz, sample at the output rate.
h = 1.0 / 2000.0
every = int(round(1.0 / (a.rate * h)))
pos, q = [0.0, 0.0, 0.0], (0.0, 0.0, 0.0, 1.0)
samples = []
steps = int(round(a.duration / h))
# The robot stands for 1 s, speeds up for 0.5 s (within the filter's acceleration bounds),
# then holds the twist.
ramp = lambda t: min(1.0, max(0.0, (t - 1.0) / 0.5))
for k in range(steps + 1):
    if k % every == 0:
        samples.append((k // every, list(pos), q))
    g = ramp((k + 0.5) * h)
    half = [0.25 * h * g * c for c in w]  # quaternion half-angle of half a step
    n = math.sqrt(sum(c * c for c in half))
    s = math.sin(n) / n if n > 0 else 1.0
    dq = (half[0] * s, half[1] * s, half[2] * s, math.cos(n))
    qm = qmul(q, dq)
    d = rotate(qm, [h * g * c for c in v])
    pos = [pos[i] + d[i] for i in range(3)]
    q = qmul(qm, dq)

rnd = random.Random(a.seed)
out = Path(a.out)
stamp = lambda i: a.start + i / a.rate
ns = lambda i: int(round(a.start * 1e9)) + int(round(i * 1e9 / a.rate))
noisy = lambda x: x + rnd.gauss(0.0, a.noise)
if a.format == "tum":
    with open(out / f"{a.name}.tum", "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for i, p, r in samples:
            f.write(f"{ns(i) / 1e9:.9f} " + " ".join(repr(noisy(c)) for c in p)
                    + " " + " ".join(repr(c) for c in r) + "\n")
elif a.format == "euroc":
    with open(out / f"{a.name}.csv", "w") as f:
        f.write("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],"
                "q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []\n")
        for i, p, r in samples:
            f.write(",".join([str(ns(i)), *(repr(c) for c in p), repr(r[3]),
                              *(repr(c) for c in r[:3])]) + "\n")
elif a.format == "csv":
    cols = ["vx", "vy", "wz"] if a.state == "planar" else ["vx", "vy", "vz", "wx", "wy", "wz"]
    full = dict(zip(["vx", "vy", "vz", "wx", "wy", "wz"], TWIST[a.state]))
    with open(out / f"{a.name}.csv", "w") as f:
        f.write("t," + ",".join(cols) + "\n")
        for i, _, _ in samples[1:]:
            g = ramp(i / a.rate)
            f.write(f"{ns(i) / 1e9:.9f},"
                    + ",".join(repr(noisy(g * full[c])) for c in cols) + "\n")
else:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    V3, Pt = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Point"]
    Qt = T["geometry_msgs/msg/Quaternion"]
    Pose = T["geometry_msgs/msg/Pose"]
    import numpy as np
    plugin = StoragePlugin.MCAP if a.format == "mcap" else StoragePlugin.SQLITE3
    with Writer(out / a.name, version=9, storage_plugin=plugin) as w_:
        if a.format in ("bag", "mcap"):
            Odom = T["nav_msgs/msg/Odometry"]
            PWC = T["geometry_msgs/msg/PoseWithCovariance"]
            TWC, Tw = T["geometry_msgs/msg/TwistWithCovariance"], T["geometry_msgs/msg/Twist"]
            conn = w_.add_connection("/vo/odom", Odom.__msgtype__, typestore=ts)
            for i, p, r in samples[1:]:
                t_ns = ns(i)
                hdr = Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="odom")
                g = ramp(i / a.rate)
                twist = Tw(linear=V3(x=noisy(g * v[0]), y=noisy(g * v[1]), z=noisy(g * v[2])),
                           angular=V3(x=noisy(g * w[0]), y=noisy(g * w[1]), z=noisy(g * w[2])))
                msg = Odom(header=hdr, child_frame_id="base_link",
                           pose=PWC(pose=Pose(position=Pt(x=p[0], y=p[1], z=p[2]),
                                              orientation=Qt(x=r[0], y=r[1], z=r[2], w=r[3])),
                                    covariance=np.zeros(36)),
                           twist=TWC(twist=twist, covariance=np.zeros(36)))
                w_.write(conn, t_ns, ts.serialize_cdr(msg, Odom.__msgtype__))
        else:
            PS = T["geometry_msgs/msg/PoseStamped"]
            conn = w_.add_connection("/mocap/robot/pose", PS.__msgtype__, typestore=ts)
            for i, p, r in samples:
                t_ns = ns(i)
                hdr = Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="world")
                msg = PS(header=hdr, pose=Pose(position=Pt(x=p[0], y=p[1], z=p[2]),
                                               orientation=Qt(x=r[0], y=r[1], z=r[2], w=r[3])))
                w_.write(conn, t_ns, ts.serialize_cdr(msg, PS.__msgtype__))
'''


def planar_spec(**over: object) -> SystemSpec:
    values: dict[str, object] = dict(
        name="floor_vo",
        space=ParamSpace(
            "floor_vo",
            (
                ParamSpec("grid_dim", "points", 5, 30, "int"),
                ParamSpec("lk_min_eps", "px", 1e-6, 1.0, "float", "log"),
            ),
        ),
        contexts=("warehouse", "office-night"),
        state="planar",
        filter=FilterSettings(rate_hz=200.0, max_accel=(2.0, 2.0, 4.0)),
    )
    values.update(over)
    return SystemSpec(**values)  # type: ignore[arg-type]


def twist6_spec() -> SystemSpec:
    return planar_spec(
        name="drone_vio",
        state="twist6",
        filter=FilterSettings(rate_hz=100.0, max_accel=(3.0, 3.0, 3.0, 6.0, 6.0, 6.0)),
    )


PARAMS = {"grid_dim": 12, "lk_min_eps": 1e-6}


@pytest.fixture
def motion(tmp_path: Path) -> Path:
    path = tmp_path / "motion.py"
    path.write_text(MOTION)
    return path


def script(tmp_path: Path, name: str, body: str) -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(body))
    return path


def run(backend: CommandBackend, params: dict | None = None, seed: int = 3,
        context: str = "warehouse") -> dict[str, float]:
    spec = backend.spec
    return backend.run_execution(
        params or PARAMS, [0.0] * spec.space.dim, seed, system=spec.name, context=context
    )


def failure(backend: CommandBackend, **kw: object) -> ExecutionFailed:
    with pytest.raises(ExecutionFailed) as info:
        run(backend, **kw)  # type: ignore[arg-type]
    exc = info.value
    assert "\n" not in exc.reason and exc.reason
    return exc


def oracle(
    times: np.ndarray, values: np.ndarray, spec: SystemSpec, origin: float | None = None,
    preset: str = "default",
) -> dict[str, float]:
    """The in-process path on the same velocities: clock from ``origin`` (default: the first
    stamp), AKF (the system's settings under ``preset``), metrics and diagnostics."""
    akf = spec.filter.akf_config(**AKF_PRESETS[preset])
    rel = np.round(times - (times[0] if origin is None else origin), 6)
    clock = np.arange(int(np.floor(rel[-1] / akf.dt + 1e-9)) + 1) * akf.dt
    obs, mask = observations_on_clock(rel, values, clock)
    trace = run_akf(obs[None], mask[None], akf, innovations=True)
    return compute_metrics(clock, trace, diagnostics=True).row(0)


# -- happy paths --------------------------------------------------------------------------------


def test_csv_metrics_are_those_of_the_in_process_path(motion: Path, tmp_path: Path) -> None:
    keep = tmp_path / "keep"
    backend = CommandBackend(
        planar_spec(),
        f"{PY} {motion} --format csv --noise 0.01 --seed {{seed}} --out {{out}}",
        keep_outputs=keep,
    )
    got = run(backend, seed=5)
    (csv,) = keep.glob("*/out/odometry.csv")
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    want = oracle(data[:, 0], data[:, 1:], backend.spec)
    assert got == pytest.approx(want, rel=1e-12, nan_ok=True)
    assert got["n_obs"] == 150  # 3 s at 50 Hz, every row on a step of its own
    assert math.isnan(got["sse"]) and got["ape"] > 0 and math.isfinite(got["sol"])
    # another seed draws other noise: the metrics follow the program's output
    assert run(backend, seed=6)["sol"] != got["sol"]


@pytest.mark.parametrize("fmt", ["tum", "bag", "mcap"])
def test_tum_and_bag_give_the_twist(fmt: str, motion: Path, tmp_path: Path) -> None:
    backend = CommandBackend(planar_spec(), f"{PY} {motion} --format {fmt} --out {{out}}")
    got = run(backend)
    n_obs = 150
    assert got["n_obs"] == n_obs
    # The oracle: the known twist on the in-process path. Each TUM observation is the mean
    # velocity between two poses (the twist at the interval's midpoint on a linear ramp),
    # stamped at the later pose; the bag carries the twist at its stamp.
    times = START + np.arange(1, n_obs + 1) / 50.0
    at = times - START - (0.01 if fmt == "tum" else 0.0)
    ramp = np.clip((at - 1.0) / 0.5, 0.0, 1.0)
    want = oracle(times, ramp[:, None] * np.array([0.4, 0.1, 0.5]), backend.spec)
    assert got["ape"] == pytest.approx(want["ape"], rel=1e-3)
    assert got["sol"] == pytest.approx(want["sol"], rel=1e-2)


def test_twist6_from_tum_and_csv(motion: Path, tmp_path: Path) -> None:
    spec = twist6_spec()
    tum = CommandBackend(spec, f"{PY} {motion} --state twist6 --format tum --out {{out}}")
    csv = CommandBackend(spec, f"{PY} {motion} --state twist6 --format csv --out {{out}}")
    a, b = run(tum), run(csv)
    assert a["n_obs"] == b["n_obs"] == 150
    assert a["ape"] == pytest.approx(b["ape"], rel=1e-3)
    assert a["sol"] == pytest.approx(b["sol"], rel=2e-2)


@pytest.mark.parametrize("fmt", ["tum", "euroc", "posebag"])
def test_ground_truth_from_a_command(fmt: str, motion: Path) -> None:
    run_cmd = f"{PY} {motion} --format csv --noise 0.02 --seed {{seed}} --out {{out}}"
    truth = f"{PY} {motion} --format {fmt} --name ground_truth --rate 200 --out {{out}}"
    backend = CommandBackend(planar_spec(), run_cmd, ground_truth=truth)
    assert backend.capabilities().has_ground_truth
    got = run(backend)
    assert math.isfinite(got["sse"])
    # the truth is the exact twist; the filter of 0.02 m/s noise is well under that squared
    assert 1e-6 < got["sse"] < 3 * 0.02**2
    noisier = CommandBackend(
        planar_spec(), run_cmd.replace("0.02", "0.2"), ground_truth=truth
    )
    assert run(noisier)["sse"] > 10 * got["sse"]


def test_ground_truth_from_a_file_with_placeholders(motion: Path, tmp_path: Path) -> None:
    mocap = tmp_path / "mocap"
    mocap.mkdir()
    os.system(f"{PY} {motion} --format tum --name office-night --rate 200 --out {mocap}")
    backend = CommandBackend(
        planar_spec(),
        f"{PY} {motion} --format tum --noise 0.001 --out {{out}}",
        ground_truth=mocap / "{context}.tum",
    )
    assert math.isfinite(run(backend, context="office-night")["sse"])
    exc = failure(backend, context="warehouse")
    assert exc.code == "ground_truth" and "warehouse.tum does not exist" in exc.reason


def test_twist6_ground_truth(motion: Path) -> None:
    backend = CommandBackend(
        twist6_spec(),
        f"{PY} {motion} --state twist6 --format csv --noise 0.01 --out {{out}}",
        ground_truth=f"{PY} {motion} --state twist6 --format tum --name ground_truth "
        "--rate 200 --out {out}",
    )
    assert 1e-7 < run(backend)["sse"] < 6 * 0.01**2


def test_parameters_reach_the_program_every_way(motion: Path, tmp_path: Path) -> None:
    dump = tmp_path / "dump.json"
    backend = CommandBackend(
        planar_spec(),
        f"{PY} {motion} --out {{out}} --params {{params_json}} --dump {dump} "
        "--seed {seed} g={grid_dim} eps={lk_min_eps} short={lk_min_eps:.2e} "
        "'{context} with spaces' {{literal}}",
    )
    run(backend, params={"grid_dim": 7, "lk_min_eps": 1e-6}, seed=42, context="OFFICE-NIGHT")
    got = json.loads(dump.read_text())
    assert got["params_json"] == {"grid_dim": 7, "lk_min_eps": 1e-6}
    assert isinstance(got["params_json"]["grid_dim"], int)
    assert yaml.safe_load(got["params_yaml"]) == {"grid_dim": 7, "lk_min_eps": 1e-6}
    rest = got["argv"][got["argv"].index("42") + 1 :]
    assert rest == ["g=7", "eps=1e-06", "short=1.00e-06", "office-night with spaces", "{literal}"]
    env = got["env"]
    assert env["APETUNE_PARAM_GRID_DIM"] == "7" and float(env["APETUNE_PARAM_LK_MIN_EPS"]) == 1e-6
    assert env["APETUNE_SEED"] == "42" and env["APETUNE_CONTEXT"] == "office-night"
    assert Path(env["APETUNE_OUT"]).name == "out"


def test_yaml_floats_read_back_as_floats() -> None:
    values = {"a": 1e-06, "b": 2.0, "c": 3, "yes": 1e20, "d-e": 0.5}
    text = to_yaml(values)
    assert yaml.safe_load(text) == values
    assert all(type(yaml.safe_load(text)[k]) is type(v) for k, v in values.items())


def test_work_folders_are_fresh_and_removed(motion: Path, tmp_path: Path) -> None:
    dump = tmp_path / "dump.json"
    backend = CommandBackend(
        planar_spec(), f"{PY} {motion} --out {{out}} --params {{params_json}} --dump {dump}"
    )
    run(backend)
    first = Path(json.loads(dump.read_text())["env"]["APETUNE_OUT"])
    run(backend)
    second = Path(json.loads(dump.read_text())["env"]["APETUNE_OUT"])
    assert first != second and not first.exists() and not second.exists()
    backend.close()


# -- hostile input ------------------------------------------------------------------------------


def test_hostile_paths_reach_the_program_as_one_word(motion: Path, tmp_path: Path) -> None:
    keep = tmp_path / "out dir; touch PWNED $(touch PWNED2) `touch PWNED3` | rm -rf x &&"
    dump = tmp_path / "dump.json"
    backend = CommandBackend(
        planar_spec(), f"{PY} {motion} --out {{out}} --dump {dump}", keep_outputs=keep
    )
    run(backend)
    argv = json.loads(dump.read_text())["argv"]
    assert argv[argv.index("--out") + 1].startswith(str(keep))
    cwd = Path(json.loads(dump.read_text())["cwd"])
    for root in {cwd, tmp_path, keep}:
        assert not any((root / p).exists() for p in ("PWNED", "PWNED2", "PWNED3"))


def test_shell_mode_quotes_every_value(motion: Path, tmp_path: Path) -> None:
    keep = tmp_path / "a b; touch PWNED $(touch PWNED2)"
    backend = CommandBackend(
        planar_spec(),
        f"cd {tmp_path} && {PY} {motion} --out {{out}} | cat",
        keep_outputs=keep,
        shell=True,
    )
    assert run(backend)["n_obs"] == 150  # the pipe and && are the user's shell
    assert not (tmp_path / "PWNED").exists() and not (tmp_path / "PWNED2").exists()


@pytest.mark.parametrize(
    ("command", "message"),
    [
        ("", "empty"),
        ("   ", "empty"),
        ("prog {nope}", "unknown placeholder '{nope}'"),
        ("prog {}", "unknown placeholder"),
        ("prog {0}", "unknown placeholder"),
        ("prog {seed!r}", "unknown placeholder"),
        ("prog {seed.real}", "unknown placeholder"),
        ("prog {seed", "bad placeholder"),
        ("prog 'unclosed", "cannot split"),
        ("no-such-program-here {out}", "not found"),
    ],
)
def test_bad_command_lines_are_refused_up_front(command: str, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("{", r"\{").replace("}", r"\}")):
        CommandBackend(planar_spec(), command.replace("prog", PY))


def test_bad_backend_settings_are_refused(motion: Path) -> None:
    cmd = f"{PY} {motion} --out {{out}}"
    seed_param = planar_spec(
        space=ParamSpace("floor_vo", (ParamSpec("seed", "", 0, 10, "int"),))
    )
    with pytest.raises(ValueError, match="reserved"):
        CommandBackend(seed_param, cmd)
    twins = planar_spec(
        space=ParamSpace(
            "floor_vo", (ParamSpec("a-b", "", 0, 1), ParamSpec("a_b", "", 0, 1))
        )
    )
    with pytest.raises(ValueError, match="environment"):
        CommandBackend(twins, cmd)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="timeout"):
            CommandBackend(planar_spec(), cmd, timeout_s=bad)
    with pytest.raises(ValueError, match="unknown"):
        CommandBackend(planar_spec(), cmd, contexts=["mars"])
    with pytest.raises(ValueError, match="at least one context"):
        CommandBackend(planar_spec(), cmd, contexts=[])
    with pytest.raises(ValueError, match="unknown placeholder"):
        CommandBackend(planar_spec(), cmd, ground_truth=Path("gt/{robot}.tum"))
    with pytest.raises(TypeError):
        CommandBackend(planar_spec(), cmd, ground_truth=3)  # type: ignore[arg-type]


def test_jobs_that_do_not_fit_are_refused_before_running(motion: Path, tmp_path: Path) -> None:
    dump = tmp_path / "dump.json"
    backend = CommandBackend(
        planar_spec(), f"{PY} {motion} --out {{out}} --dump {dump}", contexts=["warehouse"]
    )
    assert backend.capabilities().contexts == {"floor_vo": ["warehouse"]}
    cases = [
        (dict(system="vo", context="warehouse", params=PARAMS), "not 'vo'"),
        (dict(system="floor_vo", context="office-night", params=PARAMS), "not office-night"),
        (dict(system="floor_vo", context="mars", params=PARAMS), "unknown"),
        (dict(system="floor_vo", context="warehouse", params={"grid_dim": 12}), "missing"),
        (dict(system="floor_vo", context="warehouse",
              params={**PARAMS, "grid_dim": 99}), "outside"),
        (dict(system="floor_vo", context="warehouse",
              params={**PARAMS, "grid_dim": 7.5}), "integer"),
        (dict(system="floor_vo", context="warehouse",
              params={**PARAMS, "lk_min_eps": math.nan}), "outside"),
        (dict(system="floor_vo", context="warehouse", params={**PARAMS, "x": 1}), "unknown"),
    ]
    for kw, message in cases:
        params = kw.pop("params")
        with pytest.raises(ValueError, match=message):
            backend.run_execution(params, [0.0, 0.0], 1, **kw)  # type: ignore[arg-type]
    assert not dump.exists()  # nothing ran


def test_ground_truth_source_rule(tmp_path: Path) -> None:
    data = tmp_path / "gt.tum"
    data.write_text("")
    exe = tmp_path / "gt.sh"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    assert ground_truth_source(str(data)) == data
    assert ground_truth_source("mocap/{context}.tum") == Path("mocap/{context}.tum")
    assert ground_truth_source(str(exe)) == str(exe)
    assert ground_truth_source("python gt.py --out {out}") == "python gt.py --out {out}"
    for bad in ("", "  ", "'open"):
        with pytest.raises(ValueError):
            ground_truth_source(bad)


# -- failures -----------------------------------------------------------------------------------


def test_non_zero_exit_keeps_the_output_tail(tmp_path: Path) -> None:
    prog = script(tmp_path, "fail.py", """
        import sys
        for i in range(2000):
            print(f"progress line {i}")
        print("fatal: camera not found", file=sys.stderr)
        sys.exit(3)
    """)
    exc = failure(CommandBackend(planar_spec(), f"{PY} {prog}"))
    assert exc.code == "exit" and "exited with status 3" in exc.reason
    assert exc.output_tail.rstrip().endswith("fatal: camera not found")
    assert "progress line 1999" in exc.output_tail
    assert len(exc.output_tail.encode()) <= TAIL_BYTES


def test_killed_by_a_signal(tmp_path: Path) -> None:
    prog = script(tmp_path, "segv.py", "import os, signal\nos.kill(os.getpid(), signal.SIGSEGV)\n")
    exc = failure(CommandBackend(planar_spec(), f"{PY} {prog}"))
    assert exc.code == "exit" and "SIGSEGV" in exc.reason


def test_a_hanging_command_is_killed_with_its_whole_group(tmp_path: Path) -> None:
    pids = tmp_path / "pids"
    prog = script(tmp_path, "hang.py", f"""
        import os, signal, subprocess, sys, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # stubborn: only SIGKILL stops it
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
        open({str(pids)!r}, "w").write(f"{{os.getpid()}} {{child.pid}}")
        print("waiting for the robot", flush=True)
        time.sleep(600)
    """)
    backend = CommandBackend(planar_spec(), f"{PY} {prog}", timeout_s=1.0)
    began = time.monotonic()
    exc = failure(backend)
    took = time.monotonic() - began
    assert exc.code == "timeout" and "1 s" in exc.reason and "killed" in exc.reason
    assert "waiting for the robot" in exc.output_tail
    assert took < 30
    parent, child = (int(p) for p in pids.read_text().split())
    deadline = time.monotonic() + 5
    while (process_alive(parent) or process_alive(child)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not process_alive(parent) and not process_alive(child)


def test_what_a_finished_program_left_running_is_killed(tmp_path: Path, motion: Path) -> None:
    pids = tmp_path / "pids"
    prog = script(tmp_path, "leak.py", f"""
        import subprocess, sys
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
        open({str(pids)!r}, "w").write(str(child.pid))
        subprocess.run([sys.executable, {str(motion)!r}, "--out", sys.argv[1]], check=True)
    """)
    assert run(CommandBackend(planar_spec(), f"{PY} {prog} {{out}}"))["n_obs"] == 150
    child = int(pids.read_text())
    deadline = time.monotonic() + 5
    while process_alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not process_alive(child)


def writer(tmp_path: Path, name: str, content: str | bytes, filename: str) -> CommandBackend:
    """A backend whose program writes ``content`` to ``{out}/filename``."""
    data = tmp_path / f"{name}.data"
    if isinstance(content, str):
        content = textwrap.dedent(content).encode()
    data.write_bytes(content)
    prog = script(tmp_path, f"{name}.py", f"""
        import shutil, sys
        shutil.copy({str(data)!r}, sys.argv[1] + "/" + {filename!r})
    """)
    return CommandBackend(planar_spec(), f"{PY} {prog} {{out}}")


@pytest.mark.parametrize(
    ("filename", "content", "code", "message"),
    [
        ("odometry.tum", "", "output", "odometry.tum: no poses (empty file)"),
        ("odometry.tum", "# only a comment\n\n", "output", "odometry.tum: no poses"),
        ("odometry.tum", "1 2 3\n", "output", "odometry.tum:1: expected 8 columns, found 3"),
        ("odometry.tum", "0 0 0 0 0 0 0 1\n0.1 a b c d e f g\n", "output",
         "odometry.tum:2: column 2: 'a' is not a number"),
        ("odometry.tum", b"\xff\xfe\x00garbage", "output", "not a text file"),
        ("odometry.csv", "t,vx,vy,wz\n0,1,2,3\n", "output", "1 sample(s); at least 2"),
        ("odometry.tum", "nan 0 0 0 0 0 0 1\n", "output", "odometry.tum:1: column 1: nan is not"),
        ("odometry.tum", "0 0 0 0 0 0 0 0\n", "output", "quaternion norm is 0"),
        ("odometry.tum", "0 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n", "output",
         "odometry.tum:2: time 0 does not increase"),
        ("odometry.tum", "1 0 0 0 0 0 0 1\n0.5 1 0 0 0 0 0 1\n", "output",
         "odometry.tum:2: time 0.5 does not increase"),
        ("odometry.tum", "0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n", "output", "nan is not finite"),
        ("odometry.tum", "0 0 0 0 0 0 0 1\ninf 0 0 0 0 0 0 1\n", "output", "inf is not finite"),
        ("odometry.tum", "0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 0\n", "output",
         "odometry.tum:2: quaternion norm is 0"),
        ("odometry.tum", "1700000000000000000 0 0 0 0 0 0 1\n1700000000100000000 1 0 0 0 0 0 1\n",
         "time", "timestamps must be in seconds"),
        ("odometry.tum", "0 0 0 0 0 0 0 1\n0.001 0 0 0 0 0 0 1\n", "time", "one filter step"),
        ("odometry.csv", "t,vx,vy\n0,1,2\n", "output", "header 't,vx,vy' is neither"),
        ("odometry.csv", "t,vx,vy,vz,wx,wy,wz\n0,1,2,3,4,5,6\n0.1,1,2,3,4,5,6\n", "output",
         "do not match the system's state 'planar'"),
        ("odometry.csv", "t,vx,vy,wz\n", "output", "odometry.csv: no velocities"),
        ("odometry.csv", "t,vx,vy,wz\n0,1,2,3\n0.1,1,2\n", "output",
         "odometry.csv:3: expected 4 columns"),
        ("odometry.csv", "t,vx,vy,wz\n0,1,2,3\n0.1,1,inf,3\n", "output",
         "odometry.csv:3: column 3: inf is not finite"),
        ("odometry.csv", "t,vx,vy,wz\n0.1,1,2,3\n0.1,1,2,3\n", "output",
         "odometry.csv:3: time 0.1 does not increase"),
    ],
)
def test_garbled_output_fails(
    tmp_path: Path, filename: str, content: str | bytes, code: str, message: str
) -> None:
    exc = failure(writer(tmp_path, "w", content, filename))
    assert exc.code == code
    assert message in exc.reason


def test_outputs_that_are_not_files_or_too_large_fail(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    prog = script(tmp_path, "zero.py", "import os, sys\n"
                  "os.symlink('/dev/zero', sys.argv[1] + '/odometry.tum')\n")
    exc = failure(CommandBackend(planar_spec(), f"{PY} {prog} {{out}}"))
    assert "not a regular file" in exc.reason
    import robot_agent.command as command

    monkeypatch.setattr(command, "MAX_TEXT_BYTES", 100)
    big = writer(tmp_path, "big", "0 0 0 0 0 0 0 1\n" * 20, "odometry.tum")
    assert "larger than" in failure(big).reason


def test_a_start_pose_only_is_an_execution_without_observations(tmp_path: Path) -> None:
    backend = writer(tmp_path, "lost", "# never tracked\n1700000000.0 0 0 0 0 0 0 1\n",
                     "odometry.tum")
    exc = failure(backend)
    assert exc.code == "no_observation" and "start pose only" in exc.reason


def test_missing_and_ambiguous_output(tmp_path: Path, motion: Path) -> None:
    quiet = script(tmp_path, "quiet.py", "print('done, wrote nothing')\n")
    exc = failure(CommandBackend(planar_spec(), f"{PY} {quiet}"))
    assert "no odometry" in exc.reason and "wrote nothing" in exc.reason
    assert "done, wrote nothing" in exc.output_tail
    other = script(tmp_path, "other.py", "import sys; open(sys.argv[1] + '/poses.txt', 'w')\n")
    exc = failure(CommandBackend(planar_spec(), f"{PY} {other} {{out}}"))
    assert "it wrote poses.txt" in exc.reason
    both = script(tmp_path, "both.py", f"""
        import subprocess, sys
        for fmt in ("tum", "csv"):
            subprocess.run([sys.executable, {str(motion)!r}, "--format", fmt, "--out",
                            sys.argv[1]], check=True)
    """)
    exc = failure(CommandBackend(planar_spec(), f"{PY} {both} {{out}}"))
    assert "ambiguous" in exc.reason and "odometry.tum" in exc.reason


def test_bad_bags_fail(tmp_path: Path, motion: Path) -> None:
    # a bag of poses only: no nav_msgs/Odometry topic
    poses = CommandBackend(
        planar_spec(), f"{PY} {motion} --format posebag --name odometry --out {{out}}"
    )
    exc = failure(poses)
    assert "expected one topic of nav_msgs/msg/Odometry" in exc.reason
    assert "/mocap/robot/pose" in exc.reason
    # a bag folder that is not a bag, and a truncated database
    garbage = script(tmp_path, "garbage.py", """
        import os, sys
        os.mkdir(sys.argv[1] + "/odometry")
        open(sys.argv[1] + "/odometry/metadata.yaml", "w").write("rosbag2_bagfile_information: [")
    """)
    exc = failure(CommandBackend(planar_spec(), f"{PY} {garbage} {{out}}"))
    assert "odometry: not a readable bag" in exc.reason
    truncate = script(tmp_path, "truncate.py", f"""
        import pathlib, subprocess, sys
        subprocess.run([sys.executable, {str(motion)!r}, "--format", "bag", "--out",
                        sys.argv[1]], check=True)
        for db in pathlib.Path(sys.argv[1], "odometry").glob("*.db3"):
            data = db.read_bytes()
            db.write_bytes(data[: len(data) // 3])
    """)
    exc = failure(CommandBackend(planar_spec(), f"{PY} {truncate} {{out}}"))
    assert "odometry: not a readable bag" in exc.reason


def test_ground_truth_failures(tmp_path: Path, motion: Path) -> None:
    run_cmd = f"{PY} {motion} --format csv --out {{out}}"
    cases = [
        (f"{PY} {motion} --format tum --name ground_truth --start 100 --out {{out}}",
         "do not overlap"),
        (f"{PY} -c 'import sys; sys.exit(4)'", "exited with status 4"),
        (f"{PY} -c 'print(1)'", "no ground truth"),
    ]
    for truth, message in cases:
        exc = failure(CommandBackend(planar_spec(), run_cmd, ground_truth=truth))
        assert exc.code in ("ground_truth", "exit"), exc
        assert message in exc.reason
    bad = tmp_path / "gt.csv"
    bad.write_text("#timestamp,x\n1,2\n")
    exc = failure(CommandBackend(planar_spec(), run_cmd, ground_truth=bad))
    assert exc.code == "ground_truth" and "ground truth: gt.csv:1: header columns" in exc.reason


def test_a_program_that_cannot_start(tmp_path: Path) -> None:
    prog = tmp_path / "not-executable"
    prog.write_text("#!/bin/sh\necho hi\n")
    backend = CommandBackend(planar_spec(), "{out}/missing-program")
    exc = failure(backend)
    assert exc.code == "spawn" and "could not start" in exc.reason


def test_close_kills_a_running_command(tmp_path: Path) -> None:
    import threading

    pids = tmp_path / "pid"
    prog = script(tmp_path, "sleep.py", f"""
        import os, time
        open({str(pids)!r}, "w").write(str(os.getpid()))
        time.sleep(600)
    """)
    backend = CommandBackend(planar_spec(), f"{PY} {prog}", timeout_s=600)
    errors: list[BaseException] = []

    def go() -> None:
        try:
            run(backend)
        except ExecutionFailed as exc:
            errors.append(exc)

    thread = threading.Thread(target=go)
    thread.start()
    deadline = time.monotonic() + 10
    while not pids.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.1)
    backend.close()
    thread.join(timeout=10)
    assert not thread.is_alive()
    assert errors and errors[0].code == "exit"
    assert not process_alive(int(pids.read_text()))


# -- the agent command line ---------------------------------------------------------------------

REPO = Path(__file__).resolve().parents[2]
TOML = REPO / "examples" / "floor_vo" / "floor_vo.toml"


def agent_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "robot_agent.cli", *args], capture_output=True, text=True, cwd=REPO,
        timeout=120,
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--run", "true"], "--run needs --robot SYSTEM"),
        (["--systems", str(TOML), "--run", "no-such-program {out}"], "not found"),
        (["--systems", str(TOML), "--run", "true {bogus}"], "unknown placeholder '{bogus}'"),
        (["--systems", str(TOML), "--run", "true 'open"], "cannot split"),
        (["--timeout", "5"], "--timeout: only with --run CMD"),
        (["--shell", "--keep-outputs", "x"], "--keep-outputs, --shell: only with --run"),
        (["--systems", str(TOML), "--run", "true", "--timeout", "-1"], "--timeout must be"),
        (["--systems", str(TOML), "--run", "true", "--timeout", "nan"], "--timeout must be"),
        (["--systems", str(TOML), "--run", "true", "--context", "mars"], "unknown floor_vo"),
        (["--systems", str(TOML), "--run", "true", "--model", "DN"], "--run takes its contexts"),
        (["--systems", str(TOML), "--run", "true", "--ground-truth-from", "gt x",
          "--no-ground-truth"], "contradicts --no-ground-truth"),
        (["--systems", str(TOML), "--run", "true", "--ground-truth-from", "gt {nope}.tum"],
         "unknown placeholder '{nope}'"),
        (["--systems", str(TOML), "--run", "true", "--recordings", "recs"],
         "--recordings is for --robot replay"),
        (["--robot", "trivial", "--run", "true"], "not a declared system"),
        (["--robot", "mars", "--run", "true"], "not a declared system"),
        (["--model", "DN", "--akf", "kalman"], "unknown AKF preset kalman"),
        (["--systems", str(TOML), "--run", "true", "--akf", "eq12"], "unknown AKF preset eq12"),
    ],
)
def test_agent_command_line_refuses_bad_options(args: list[str], message: str) -> None:
    done = agent_cli(*args, "--connect", "tcp/127.0.0.1:9")
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith("error: ") and message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr


def test_agent_command_line_builds_the_command_backend(tmp_path: Path) -> None:
    # A valid setup gets as far as connecting (nothing listens on port 9): exit 1, one line.
    done = agent_cli(
        "--systems", str(TOML), "--context", "warehouse", "--run", f"{PY} -c pass",
        "--ground-truth-from", str(tmp_path / "{context}.tum"), "--timeout", "5",
        "--keep-outputs", str(tmp_path / "keep"), "--connect", "tcp/127.0.0.1:9",
        "--connect-timeout", "1",
    )
    assert done.returncode == 1, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "Traceback" not in done.stderr
    assert (tmp_path / "keep").is_dir()


def test_the_command_backend_filters_with_the_jobs_preset(motion: Path) -> None:
    """The job's preset on the system's own filter settings; diagnostics from the same run;
    only the presets it was given are offered."""
    cmd = f"{PY} {motion} --format csv --noise 0.02 --seed {{seed}} --out {{out}}"
    backend = CommandBackend(planar_spec(), cmd, keep_outputs=None)
    assert backend.capabilities().filters == ["default", "paper"]
    default, paper = run(backend), backend.run_execution(
        PARAMS, [0.0] * backend.spec.space.dim, 3, system=backend.spec.name,
        context="warehouse", akf="paper")
    assert paper["ape"] != pytest.approx(default["ape"], rel=1e-6)
    assert paper["n_obs"] == default["n_obs"] == paper["n_innovations"]
    assert 0.0 <= paper["ljung_box_p"] <= 1.0 and paper["nis_ratio"] > 0
    only = CommandBackend(planar_spec(), cmd, filters=["default"])
    assert only.capabilities().filters == ["default"]
    with pytest.raises(ValueError, match="unknown AKF preset 'paper'"):
        only.run_execution(PARAMS, [0.0] * only.spec.space.dim, 3, system=only.spec.name,
                           context="warehouse", akf="paper")
    with pytest.raises(ValueError, match="unknown AKF preset"):
        CommandBackend(planar_spec(), cmd, filters=["kalman"])


@pytest.mark.parametrize("state", ["planar", "twist6"])
def test_a_kept_folder_holds_the_filter_estimate_for_evo(state: str, motion: Path,
                                                         tmp_path: Path) -> None:
    from evo.core import metrics, sync
    from evo.tools import file_interface

    spec = planar_spec() if state == "planar" else twist6_spec()
    truth = (f"{PY} {motion} --state {state} --format tum --name ground_truth --rate 200 "
             "--out {out}")
    rmse = {}
    for noise in ("0.0005", "0.005"):
        keep = tmp_path / f"keep-{noise}"
        backend = CommandBackend(
            spec, f"{PY} {motion} --state {state} --format tum --noise {noise} --seed {{seed}} "
            "--out {out}", ground_truth=truth, keep_outputs=keep)
        got = run(backend)
        (work,) = keep.iterdir()
        assert sorted(p.name for p in work.iterdir()) == [
            "filter.tum", "out", "output.log", "params.json", "params.yaml", "truth",
            "truth-output.log"]
        est = file_interface.read_tum_trajectory_file(str(work / "filter.tum"))
        ref = file_interface.read_tum_trajectory_file(str(work / "truth" / "ground_truth.tum"))
        # on the odometry's clock (Unix time), at the filter's rate, over the execution
        assert est.timestamps[0] == pytest.approx(START + 1 / 50)
        rate = spec.filter.rate_hz
        assert np.allclose(np.diff(est.timestamps), 1 / rate, atol=1e-5)
        assert est.num_poses == 1 + round((got["n_obs"] - 1) * rate / 50)
        ref, est = sync.associate_trajectories(ref, est)
        est.align(ref)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))
        rmse[noise] = float(ape.get_statistic(metrics.StatisticsType.rmse))
        assert ref.num_poses > 250
    # the estimate follows the program's odometry: ~1 m of driving within a centimetre, and
    # ten times the pose noise shows in it
    assert rmse["0.0005"] < 0.01, rmse
    assert rmse["0.005"] > 2 * rmse["0.0005"], rmse
