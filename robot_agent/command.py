"""The command backend: run the user's own program once per execution and score its odometry.

A robot the product does not simulate is tuned by a command line (``apetune agent --systems FILE
--run 'CMD …'``). Per execution :class:`CommandBackend`:

1. makes a fresh work folder holding ``params.json`` and ``params.yaml`` (the parameters in
   physical units, exactly as the server sent them) and an empty output folder ``{out}``;
2. runs the command. The command line is split into words with ``shlex.split`` first, and the
   placeholders are filled in *inside* each word afterwards, so a value never splits a word nor
   reaches a shell: ``{params_json}``, ``{params_yaml}``, ``{out}``, ``{seed}``, ``{context}`` and
   ``{<parameter name>}`` (e.g. ``{grid_dim}``; ``{{``/``}}`` are literal braces, a format spec as
   in ``{lk_min_eps:.3g}`` is allowed). The same values are in the environment:
   ``APETUNE_PARAM_<NAME>`` (upper case, ``-`` as ``_``), ``APETUNE_SEED``, ``APETUNE_CONTEXT``,
   ``APETUNE_OUT``, ``APETUNE_PARAMS_JSON``, ``APETUNE_PARAMS_YAML``. **No shell** is involved
   unless the user asks for one (``shell=True``, ``--shell``): the whole line then goes to
   ``/bin/sh -c`` with every placeholder value quoted by ``shlex.quote``;
3. waits at most ``timeout_s``; the command runs in a process group of its own, and that whole
   group is killed on a timeout (SIGTERM, SIGKILL 2 s later) and whatever the program left
   running in it is killed when it exits;
4. reads the odometry the program wrote to ``{out}``. Discovery rule: exactly one of

   * ``odometry.tum`` — a TUM trajectory (``t x y z qx qy qz qw``, t in s);
   * ``odometry.csv`` — body velocities with a header row, ``t,vx,vy,wz`` (planar) or
     ``t,vx,vy,vz,wx,wy,wz`` (twist6), in s, m/s and rad/s;
   * ``odometry/`` — a ROS 2 bag (SQLite3 or MCAP) with one ``nav_msgs/msg/Odometry`` topic;
     its ``twist`` (body frame) at the header stamps;

   must exist (none or several is a failure); it is read strictly by :mod:`tuner.formats`
   (a garbled file fails with ``<file>:<line>: <what>``). Poses become body velocities between
   consecutive poses, each stamped at the later pose's time. A TUM file holding only the start
   pose is an execution in which the pipeline never tracked: it fails with code
   ``no_observation`` (there is no span to average APE over); an empty output is a failure;
5. puts the velocities on the filter clock (``spec.filter.rate_hz``, starting at the first
   odometry time), runs the AKF with ``spec.filter.akf_config()`` and scores the whole
   execution with :func:`perception.metrics.compute_metrics`. SSE is NaN without ground truth.
   With ``keep_outputs`` the work folder also keeps ``filter.tum``: the filter's estimate (its
   posterior velocity integrated into poses from the origin, :mod:`tuner.trajectories`) on the
   odometry's clock, to compare with ``evo_ape``/``evo_traj`` against the program's own
   ``out/odometry.tum`` or the ground truth.

Ground truth, when given, is either a file (:class:`~pathlib.Path`; placeholders allowed in the
path, e.g. ``mocap/{context}-{seed}.tum``) or a second command (a ``str``, same placeholders;
its ``{out}`` is a folder of its own) that writes ``ground_truth.tum``, ``ground_truth.csv``
(EuRoC: ``timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z, …``) or ``ground_truth/`` (a ROS 2
bag with one ``geometry_msgs/msg/PoseStamped`` or ``nav_msgs/msg/Odometry`` topic, its poses).
A ground-truth file is read by its suffix: ``.csv`` EuRoC, a folder a bag, anything else TUM.
Its poses are differentiated at 10 Hz as the product does with motion capture
(:func:`perception.poses.planar_body_velocity`, ``rate=10``), on the odometry's clock.

Every failure of an execution — non-zero exit, timeout, missing/empty/garbled output,
timestamps that do not increase, non-finite values, ground truth that does not overlap —
raises :class:`ExecutionFailed` with a one-line reason and the tail of the program's output;
never a made-up metric. Wrong ``params``/``system``/``context`` (the server and the agent
disagree about the system) raise ``ValueError`` instead: that is not the execution's fault.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shlex
import shutil
import signal
import string
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from perception.akf import AKF_PRESETS, AKFConfig, run_akf
from perception.metrics import compute_metrics
from perception.odometry import observations_on_clock
from perception.poses import body_twist, planar_body_velocity
from robot_agent.backends import ExecutionFailed, RobotBackend
from robot_agent.contract.messages import MAX_REASON_CHARS, TAIL_BYTES, Capabilities
from tuner.formats import (
    Trajectory,
    VelocityTrack,
    read_euroc,
    read_tum,
    read_velocity_csv,
    write_tum,
)
from tuner.formats.bags import ODOMETRY, POSE_STAMPED, read_odometry, read_poses, topics

__all__ = ["MAX_REASON_CHARS", "TAIL_BYTES", "CommandBackend", "ExecutionFailed"]

if TYPE_CHECKING:
    from tuner.registry import SystemSpec

#: Placeholders every command gets besides the parameters' names.
RESERVED_PLACEHOLDERS: tuple[str, ...] = ("params_json", "params_yaml", "out", "seed", "context")
#: What the program may write to ``{out}`` (the discovery rule, see the module doc).
ODOMETRY_NAMES: tuple[str, ...] = ("odometry.tum", "odometry.csv", "odometry")
TRUTH_NAMES: tuple[str, ...] = ("ground_truth.tum", "ground_truth.csv", "ground_truth")
#: With ``keep_outputs``: the filter's estimate (TUM poses), next to ``out/`` in the work folder.
FILTER_NAME = "filter.tum"
#: Longest execution (s) accepted: a guard against nanosecond stamps read as seconds.
MAX_DURATION_S = 3600.0
#: Largest text output read (an hour of 200 Hz TUM poses is ~70 MiB).
MAX_TEXT_BYTES = 512 << 20
#: Seconds between SIGTERM and SIGKILL when a command is stopped.
KILL_GRACE_S = 2.0
#: Rate (Hz) at which ground-truth poses are differentiated, as with motion capture.
TRUTH_RATE_HZ = 10.0


class CommandBackend(RobotBackend):
    """One declared system run by the user's command (see the module doc for the contract).

    ``spec``: the system (``tuner.registry.SystemSpec``). ``run``: the command line.
    ``contexts``: the contexts this robot can run now (default: all of the spec's).
    ``ground_truth``: a file (Path) or a command (str), or None (SSE NaN).
    ``timeout_s``: per command. ``keep_outputs``: keep each execution's work folder under this
    folder (default: a temporary folder, removed after each execution). ``shell``: run the line
    through ``/bin/sh -c`` (placeholder values shell-quoted) instead of splitting it.
    """

    def __init__(
        self,
        spec: SystemSpec,
        run: str,
        *,
        contexts: Sequence[str] | None = None,
        ground_truth: str | Path | None = None,
        timeout_s: float = 600.0,
        keep_outputs: Path | None = None,
        shell: bool = False,
        filters: Sequence[str] | None = None,
    ) -> None:
        # The spec itself guarantees a known state and one max_accel per state axis.
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout must be a positive number of seconds, not {timeout_s!r}")
        self.spec = spec
        self.timeout_s = float(timeout_s)
        self.shell = bool(shell)
        self.akf = spec.filter.akf_config()
        # the presets' adaptation rules on this system's declared filter settings
        offered = list(AKF_PRESETS) if filters is None else list(dict.fromkeys(filters))
        unknown = [f for f in offered if f not in AKF_PRESETS]
        if unknown or not offered:
            raise ValueError(f"unknown AKF preset {', '.join(unknown) or '(none)'}; choose "
                             f"from {', '.join(AKF_PRESETS)}")
        self._filters = {name: spec.filter.akf_config(**AKF_PRESETS[name]) for name in offered}
        names = spec.space.names
        clash = sorted(set(names) & set(RESERVED_PLACEHOLDERS))
        if clash:
            raise ValueError(
                f"system '{spec.name}': parameter names {', '.join(clash)} are reserved "
                "placeholders of the command backend; rename them"
            )
        env_names = [_env_name(n) for n in names]
        if len(set(env_names)) != len(env_names):
            raise ValueError(
                f"system '{spec.name}': parameter names collide as environment variables "
                f"({', '.join(names)})"
            )
        chosen = list(spec.contexts) if contexts is None else list(contexts)
        if not chosen:
            raise ValueError("the command backend needs at least one context")
        self.contexts = sorted({spec.normalise_context(c) for c in chosen})
        self._run = _Command(run, names, self.shell, "--run")
        self._truth_cmd: _Command | None = None
        self._truth_file: str | None = None
        if isinstance(ground_truth, Path):
            self._truth_file = str(ground_truth)
            _check_template(self._truth_file, names, "--ground-truth-from")
        elif isinstance(ground_truth, str):
            self._truth_cmd = _Command(ground_truth, names, self.shell, "--ground-truth-from")
        elif ground_truth is not None:
            raise TypeError("ground_truth must be a Path (a file), a str (a command) or None")
        self.keep_outputs = None if keep_outputs is None else Path(keep_outputs)
        if self.keep_outputs is not None:
            self.keep_outputs.mkdir(parents=True, exist_ok=True)
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._running: subprocess.Popen[bytes] | None = None

    @property
    def has_ground_truth(self) -> bool:
        return self._truth_cmd is not None or self._truth_file is not None

    def capabilities(self) -> Capabilities:
        return Capabilities(
            systems=[self.spec.name],
            contexts={self.spec.name: list(self.contexts)},
            has_ground_truth=self.has_ground_truth,
            filters=list(self._filters),
        )

    def run_execution(
        self,
        params: Mapping[str, float | int],
        theta: Sequence[float],
        seed: int,
        *,
        system: str,
        context: str,
        akf: str = "default",
    ) -> dict[str, float]:
        """Run the command once with ``params`` and return its metrics (with the consistency
        diagnostics of the same filter run, filtered with preset ``akf``); raises
        :class:`ExecutionFailed` when the execution yields no usable odometry."""
        if akf not in self._filters:
            raise ValueError(f"unknown AKF preset {akf!r}; this robot runs "
                             f"{', '.join(self._filters)}")
        if system != self.spec.name:
            raise ValueError(f"this backend runs system '{self.spec.name}', not '{system}'")
        context = self.spec.normalise_context(context)
        if context not in self.contexts:
            raise ValueError(f"this robot runs contexts {', '.join(self.contexts)}, not {context}")
        self.spec.space.to_theta(params)  # names, ranges and integers, or ValueError
        values = {n: _plain(params[n]) for n in self.spec.space.names}
        work = Path(tempfile.mkdtemp(prefix=f"{_safe(context)}-seed{int(seed)}-", dir=self._root()))
        try:
            return self._execute(work, values, int(seed), context, self._filters[akf])
        finally:
            if self.keep_outputs is None:
                shutil.rmtree(work, ignore_errors=True)

    def close(self) -> None:
        """Kill a command still running (an aborted agent) and remove temporary folders."""
        if self._running is not None:
            _kill_group(self._running)
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    # -- one execution ------------------------------------------------------------------------

    def _execute(
        self, work: Path, values: dict[str, int | float], seed: int, context: str,
        akf: AKFConfig,
    ) -> dict[str, float]:
        params_json = work / "params.json"
        params_yaml = work / "params.yaml"
        params_json.write_text(json.dumps(values, indent=2) + "\n")
        params_yaml.write_text(to_yaml(values))
        out = work / "out"
        out.mkdir()
        fields: dict[str, object] = {
            **values,
            "params_json": str(params_json),
            "params_yaml": str(params_yaml),
            "seed": seed,
            "context": context,
            "out": str(out),
        }
        log = work / "output.log"
        self._spawn(self._run, fields, log, "the command")
        state = self.spec.state
        path = _discover(out, ODOMETRY_NAMES, "odometry", _tail(log))
        try:
            vel = _checked(_read_odometry(path, state), state, "odometry")
        except ExecutionFailed as exc:
            raise ExecutionFailed(exc.reason, _tail(log), code=exc.code) from None
        if vel is None:
            # The wire's APE must be a number, and without observations there is no time span
            # to average it over: no metric is made up, the execution fails as "no_observation".
            raise ExecutionFailed(
                "the odometry holds its start pose only: the pipeline never tracked "
                "(no observation)", _tail(log), code="no_observation",
            )
        truth = self._truth(work, fields) if self.has_ground_truth else None
        # A kept folder also holds the filter's estimate, for evo next to the program's own
        keep = work / FILTER_NAME if self.keep_outputs is not None else None
        try:
            return self._score(vel, truth, akf, keep)
        except ExecutionFailed as exc:
            raise ExecutionFailed(exc.reason, _tail(log), code=exc.code) from None

    def _truth(self, work: Path, fields: dict[str, object]) -> VelocityTrack:
        """Ground-truth body velocities at 10 Hz (times on the odometry's time base)."""
        if self._truth_cmd is not None:
            out = work / "truth"
            out.mkdir()
            log = work / "truth-output.log"
            truth_fields = {**fields, "out": str(out)}
            self._spawn(self._truth_cmd, truth_fields, log, "the ground-truth command")
            tail = _tail(log)
            path = _discover(out, TRUTH_NAMES, "ground truth", tail, code="ground_truth")
        else:
            tail = ""
            path = Path(_fill(self._truth_file or "", fields, quote=False))
            if not path.exists():
                raise ExecutionFailed(f"ground truth: {path} does not exist", code="ground_truth")
        try:
            poses = _read_truth(path)
            return _truth_velocity(poses, self.spec.state)
        except ExecutionFailed as exc:
            reason = f"ground truth: {exc.reason}"
            raise ExecutionFailed(reason, tail, code="ground_truth") from None

    def _score(
        self, vel: VelocityTrack, truth: VelocityTrack | None, akf: AKFConfig,
        keep: Path | None = None,
    ) -> dict[str, float]:
        """Metrics of the odometry ``vel`` (and SSE against ``truth``) filtered with ``akf``;
        with ``keep`` also the filter's estimate as TUM poses there (times on the odometry's
        clock)."""
        t0 = float(vel.t[0])
        dt = akf.dt
        span = float(_relative(vel.t[-1:], t0)[0])
        clock = np.arange(int(np.floor(span / dt + 1e-9)) + 1) * dt
        if len(clock) < 2:
            raise ExecutionFailed(
                f"the odometry spans {span:.3g} s, less than one filter step ({dt:g} s)",
                code="time",
            )
        # Relative times rounded to 1 µs: absolute Unix stamps carry ~0.2 µs of float64
        # rounding, enough to push an observation onto the next filter step.
        obs, mask = observations_on_clock(_relative(vel.t, t0), vel.v, clock)
        trace = run_akf(obs[None], mask[None], akf, innovations=True)
        if keep is not None:
            from tuner.trajectories import filter_trajectory  # only for kept folders

            write_tum(keep, filter_trajectory(clock, trace.x[0], t0),
                      comment="the AKF's estimate of the odometry next to it (apetune)")
        if truth is None:
            return compute_metrics(clock, trace, diagnostics=True).row(0)
        tt = _relative(truth.t, t0)
        keep = (tt >= clock[0] - 1e-9) & (tt <= clock[-1] + 1e-9)
        if np.count_nonzero(keep) < 2:
            raise ExecutionFailed(
                "ground truth: its times do not overlap the odometry's "
                f"({truth.t[0]:.6f}..{truth.t[-1]:.6f} s against {t0:.6f}..{vel.t[-1]:.6f} s; "
                "both must be on one time base)",
                code="ground_truth",
            )
        return compute_metrics(clock, trace, truth.v[None, keep], tt[keep],
                               diagnostics=True).row(0)

    def _spawn(self, cmd: _Command, fields: Mapping[str, object], log: Path, what: str) -> None:
        argv = cmd.argv(fields)
        env = {**os.environ, **_environment(fields, self.spec.space.names)}
        with log.open("wb") as sink:
            try:
                proc = subprocess.Popen(
                    argv, stdin=subprocess.DEVNULL, stdout=sink, stderr=subprocess.STDOUT,
                    env=env, start_new_session=True,
                )
            except OSError as exc:
                raise ExecutionFailed(
                    f"{what} could not start: {argv[0]}: {exc.strerror or exc}", code="spawn"
                ) from None
            self._running = proc
            try:
                exited = _wait_unreaped(proc, self.timeout_s)
                if not exited:
                    _kill_group(proc)
                    raise ExecutionFailed(
                        f"{what} did not finish within {self.timeout_s:g} s; "
                        "its process group was killed",
                        _tail(log),
                        code="timeout",
                    )
                # The leader is a zombie until reaped, so its group id cannot be reused yet:
                # whatever it left running in the group is killed before anything reads {out}.
                _signal_group(proc.pid, signal.SIGKILL)
                status = proc.wait()
            finally:
                self._running = None
        if status != 0:
            how = (
                f"was killed by signal {signal.Signals(-status).name}"
                if status < 0 and -status in signal.valid_signals()
                else f"exited with status {status}"
            )
            raise ExecutionFailed(f"{what} {how}", _tail(log), code="exit")

    def _root(self) -> Path:
        if self.keep_outputs is not None:
            return self.keep_outputs
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="apetune-command-")
        return Path(self._tmp.name)


def _relative(t: np.ndarray, t0: float) -> np.ndarray:
    return np.round(np.asarray(t, dtype=float) - t0, 6)


# -- command lines ---------------------------------------------------------------------------


class _Command:
    """A command-line template, checked once: every placeholder must be known."""

    def __init__(self, template: str, names: Sequence[str], shell: bool, option: str) -> None:
        if not isinstance(template, str) or not template.strip():
            raise ValueError(f"{option}: the command is empty")
        self.template = template
        self.shell = shell
        try:
            self.words = shlex.split(template)
        except ValueError as exc:
            raise ValueError(f"{option}: cannot split the command line: {exc}") from None
        for word in self.words:
            _check_template(word, names, option)
        if not shell:
            exe = self.words[0]
            if "{" not in exe and shutil.which(exe) is None:
                raise ValueError(f"{option}: program '{exe}' not found or not executable")

    def argv(self, fields: Mapping[str, object]) -> list[str]:
        if self.shell:
            return ["/bin/sh", "-c", _fill(self.template, fields, quote=True)]
        return [_fill(w, fields, quote=False) for w in self.words]


def _check_template(text: str, names: Sequence[str], option: str) -> None:
    known = set(names) | set(RESERVED_PLACEHOLDERS)
    try:
        parsed = list(string.Formatter().parse(text))
    except ValueError as exc:
        raise ValueError(f"{option}: bad placeholder in '{text}': {exc}") from None
    for _, field, spec, conversion in parsed:
        if field is None:
            continue
        if conversion is not None or not field or field not in known:
            raise ValueError(
                f"{option}: unknown placeholder '{{{field}}}' in '{text}'; known: "
                + ", ".join(f"{{{k}}}" for k in (*RESERVED_PLACEHOLDERS, *names))
            )
        if spec and ("{" in spec):
            raise ValueError(f"{option}: nested placeholders are not supported in '{text}'")


def _fill(text: str, fields: Mapping[str, object], *, quote: bool) -> str:
    """``text`` with its placeholders replaced (values shell-quoted when ``quote``)."""
    parts = []
    for literal, field, spec, _ in string.Formatter().parse(text):
        parts.append(literal)
        if field is None:
            continue
        value = fields[field]
        try:
            shown = format(value, spec) if spec else _text(value)
        except ValueError as exc:
            raise ValueError(f"placeholder '{{{field}:{spec}}}': {exc}") from None
        parts.append(shlex.quote(shown) if quote else shown)
    return "".join(parts)


def _text(value: object) -> str:
    """A placeholder's text: ints as digits, floats in their shortest exact form."""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _plain(value: object) -> int | float:
    if isinstance(value, bool):
        raise ValueError(f"parameter value {value!r} is not a number")
    if isinstance(value, int | np.integer):
        return int(value)
    return float(value)  # type: ignore[arg-type]


def _env_name(name: str) -> str:
    return "APETUNE_PARAM_" + name.upper().replace("-", "_")


def _environment(fields: Mapping[str, object], names: Sequence[str]) -> dict[str, str]:
    env = {_env_name(n): _text(fields[n]) for n in names}
    env.update(
        APETUNE_SEED=str(fields["seed"]),
        APETUNE_CONTEXT=str(fields["context"]),
        APETUNE_OUT=str(fields["out"]),
        APETUNE_PARAMS_JSON=str(fields["params_json"]),
        APETUNE_PARAMS_YAML=str(fields["params_yaml"]),
    )
    return env


_YAML_PLAIN_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")
_YAML_WORDS = {"y", "yes", "n", "no", "true", "false", "on", "off", "null"}


def to_yaml(values: Mapping[str, int | float]) -> str:
    """``name: value`` lines that YAML 1.1 and 1.2 readers (PyYAML, ROS 2) parse back to the
    same numbers: a float always carries a ``.`` (PyYAML reads ``1e-06`` as a string)."""
    lines = []
    for name, value in values.items():
        key = name if _YAML_PLAIN_KEY.match(name) and name.lower() not in _YAML_WORDS else (
            json.dumps(name)
        )
        if isinstance(value, float):
            text = repr(value)
            if "." not in text and "e" in text:
                mantissa, exponent = text.split("e")
                text = f"{mantissa}.0e{exponent}"
            elif "." not in text:
                text += ".0"
        else:
            text = str(int(value))
        lines.append(f"{key}: {text}")
    return "\n".join(lines) + "\n"


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", text)[:40]


# -- processes -------------------------------------------------------------------------------


def _wait_unreaped(proc: subprocess.Popen[bytes], timeout: float) -> bool:
    """Wait until ``proc`` exits without reaping it (its pid, hence its process group id, stays
    taken); False on timeout."""
    deadline = time.monotonic() + timeout
    pause = 0.0005
    while True:
        try:
            info = os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
        except ChildProcessError:
            return True  # already reaped
        if info is not None and info.si_pid == proc.pid:
            return True
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        time.sleep(min(pause, left))
        pause = min(pause * 2, 0.02)


def _signal_group(pgid: int, sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM the process group, SIGKILL it after :data:`KILL_GRACE_S`, reap the leader."""
    _signal_group(proc.pid, signal.SIGTERM)
    _wait_unreaped(proc, KILL_GRACE_S)  # unreaped: the group id stays ours for the SIGKILL
    _signal_group(proc.pid, signal.SIGKILL)
    proc.wait()


def _tail(log: Path) -> str:
    try:
        with log.open("rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - TAIL_BYTES))
            data = f.read()
    except OSError:
        return ""
    return data.decode("utf-8", errors="replace")


# -- reading what the program wrote (tuner.formats) ------------------------------------------


def _discover(
    out: Path, names: Sequence[str], what: str, tail: str, *, code: str = "output"
) -> Path:
    found = [out / n for n in names if (out / n).exists()]
    if len(found) == 1:
        return found[0]
    if not found:
        listing = sorted(p.name for p in out.iterdir())[:8]
        wrote = f"; it wrote {', '.join(listing)}" if listing else "; it wrote nothing"
        raise ExecutionFailed(
            f"no {what} in the output folder: expected {', '.join(names[:-1])} or "
            f"{names[-1]}/ (a ROS 2 bag){wrote}",
            tail,
            code=code,
        )
    raise ExecutionFailed(
        f"ambiguous {what}: {', '.join(p.name for p in found)} were all written; write one",
        tail,
        code=code,
    )


def _readable(path: Path) -> None:
    """A text output must be a regular file (a device or a fifo would be read forever) of at
    most :data:`MAX_TEXT_BYTES`."""
    if not path.is_file():
        raise ExecutionFailed(f"{path.name}: not a regular file")
    size = path.stat().st_size
    if size > MAX_TEXT_BYTES:
        raise ExecutionFailed(
            f"{path.name}: {size >> 20} MiB, larger than {MAX_TEXT_BYTES >> 20} MiB"
        )


def _format_error(exc: ValueError, folder: Path) -> str:
    """A reader's one-line message, with the execution's folder cut from the file names."""
    return str(exc).replace(f"{folder}{os.sep}", "")


def _one_topic(bag: Path, msgtypes: tuple[str, ...]) -> str:
    found = topics(bag)
    match = sorted(t for t, m in found.items() if m in msgtypes)
    if len(match) != 1:
        seen = ", ".join(f"{t} ({m})" for t, m in sorted(found.items()))
        raise ExecutionFailed(
            f"bag {bag.name}: expected one topic of {' or '.join(msgtypes)}, found "
            f"{len(match)}" + (f"; topics: {seen}" if seen else "")
        )
    return match[0]


def _read_odometry(path: Path, state: str) -> Trajectory | VelocityTrack:
    """TUM poses, a body-velocity CSV, or the twist of a bag's one ``nav_msgs/Odometry``."""
    try:
        if path.is_dir():
            _, track = read_odometry(path, _one_topic(path, (ODOMETRY,)))
            return track.to_planar() if state == "planar" else track
        _readable(path)
        if path.suffix == ".csv":
            track = read_velocity_csv(path)
            if track.planar != (state == "planar"):
                raise ExecutionFailed(
                    f"{path.name}: columns {'t,vx,vy,wz' if track.planar else 't,vx,..,wz'} "
                    f"do not match the system's state '{state}'"
                )
            return track
        return read_tum(path)
    except ExecutionFailed:
        raise
    except ValueError as exc:  # FormatError, BagError: one line naming the file and the problem
        raise ExecutionFailed(_format_error(exc, path.parent)) from None


def _read_truth(path: Path) -> Trajectory:
    """TUM, EuRoC (``.csv``) or the poses of a bag's one ``PoseStamped``/``Odometry`` topic."""
    try:
        if path.is_dir():
            return read_poses(path, _one_topic(path, (POSE_STAMPED, ODOMETRY)))
        _readable(path)
        return read_euroc(path) if path.suffix.lower() == ".csv" else read_tum(path)
    except ExecutionFailed:
        raise
    except ValueError as exc:
        raise ExecutionFailed(_format_error(exc, path.parent)) from None


# -- poses to body velocities ----------------------------------------------------------------


def _check_span(t: np.ndarray, what: str) -> None:
    if len(t) < 2:
        raise ExecutionFailed(f"{what}: {len(t)} sample(s); at least 2 are needed")
    if t[-1] - t[0] > MAX_DURATION_S:
        raise ExecutionFailed(
            f"{what}: spans {t[-1] - t[0]:.3g} s, more than {MAX_DURATION_S:g} s "
            "(timestamps must be in seconds)",
            code="time",
        )


def _checked(
    odometry: Trajectory | VelocityTrack, state: str, what: str
) -> VelocityTrack | None:
    """The odometry's body velocities; None for a trajectory of its start pose only (the
    pipeline never reported a motion). Poses are differentiated between consecutive samples
    (:mod:`perception.poses`, midpoint convention), each velocity stamped at the later pose:
    the time the pipeline knew it."""
    if isinstance(odometry, VelocityTrack):
        _check_span(odometry.t, what)
        return odometry
    if len(odometry) == 1:
        return None
    _check_span(odometry.t, what)
    if state == "planar":
        _, v = planar_body_velocity(odometry.t, odometry.planar())
    else:
        _, v = body_twist(odometry.t, odometry.position, odometry.orientation)
    return VelocityTrack(odometry.t[1:], v)


def _truth_velocity(poses: Trajectory, state: str) -> VelocityTrack:
    """Ground-truth body velocity at :data:`TRUTH_RATE_HZ` (downsampled, then differentiated,
    as the product does with motion capture)."""
    if len(poses) < 2:
        raise ExecutionFailed(f"{len(poses)} pose(s); at least 2 are needed")
    try:
        return poses.body_velocity(planar=state == "planar", rate=TRUTH_RATE_HZ)
    except ValueError as exc:
        raise ExecutionFailed(f"cannot differentiate it at {TRUTH_RATE_HZ:g} Hz: {exc}") from None


def ground_truth_source(text: str) -> str | Path:
    """How ``--ground-truth-from TEXT`` is read: a command when it has more than one word or names
    an executable file, otherwise a file (placeholders allowed, e.g. ``mocap/{context}.tum``)."""
    try:
        words = shlex.split(text)
    except ValueError as exc:
        raise ValueError(f"--ground-truth-from: cannot split '{text}': {exc}") from None
    if not words:
        raise ValueError("--ground-truth-from is empty")
    if len(words) > 1:
        return text
    path = Path(words[0])
    if path.is_file() and os.access(path, os.X_OK):
        return text
    return path
