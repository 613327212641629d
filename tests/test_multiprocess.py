"""Several processes on JAX's distributed runtime, on this machine: train.py and
eval.py as two local processes (subprocesses, a free port, gloo collectives
on CPU). One reduced 2-process run is shared by the module; it is resumed
with two processes, and that continuation's process 1 is killed after its
first checkpoint: the survivor must end with one line, in seconds, and the
folder keeps loading and flying. The 2-process sweep must equal the 1-process
sweep cell for cell; two processes with one device each must train as one
process with two devices (given its keys), bit for bit; bad input fails with
one line and exit status 2. The checks that start JAX in these processes (the
runs that train or sweep, two processes that disagree on their flags or their
env count) and the one that waits out a connect timeout are behind -m slow;
the flags refused before JAX starts, each a fraction of a second, are not."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import serialization

import dronegates_jax as dg
from conftest import FAST_COMPILE

ROOT = Path(__file__).resolve().parents[1]
EPOCH_STEPS = 1600  # 5 training steps of 64 envs x 5 steps x 1 batch of the residual preset
SMALL = ["--num-envs", "64", "--timesteps", str(4 * EPOCH_STEPS), "--epochs", "4", "--episodes", "64",
         "--preset", "residual"]  # its steering prior flies after so few steps (the default does not)
PROGRESS = ("train [", "sweep [", "sweep (process")  # the progress bar's lines


# The PPO loop on test_ppo_loop's point mass: one process with two (forced)
# devices, or each of two processes with one, drawing the envs' and epochs'
# keys as the one process does and taking its share (a subclass of the
# loop), so both must give the same parameters bit for bit.
ALIGNED = """
import json, os, sys
import jax
if len(sys.argv) > 2:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=sys.argv[2], num_processes=2, process_id=int(sys.argv[3]))
import numpy as np
sys.path.insert(0, os.path.join(os.environ["PYTHONPATH"], "tests"))
from test_ppo_loop import EPISODE, SETTINGS, PointMass, factory, wrap
from dronegates_jax.training.ppo_loop import PPOLoop


class OneProcessKeys(PPOLoop):
    def share(self, keys):
        return keys[self.process_index * self.devices:(self.process_index + 1) * self.devices]

    def _process_key(self, key):
        return jax.random.fold_in(key, 0)

    def _env_keys(self, key_env):
        return self.share(jax.random.split(key_env, self.num_envs).reshape(self.devices * self.processes, -1, 2))

    def _epoch_keys(self, state):
        epoch_key, local_key = jax.random.split(state.key)
        return self.share(jax.random.split(epoch_key, self.devices * self.processes)), local_key


loop = OneProcessKeys(wrap(PointMass(), episode_length=EPISODE, action_repeat=1), SETTINGS, factory, 16,
                      devices=2 // jax.process_count(), training_steps_per_epoch=3)
state = loop.init(7)
for _ in range(2):
    state, _ = loop.epoch(state)
if jax.process_index() == 0:
    print(json.dumps([np.asarray(x).tolist() for x in jax.tree.leaves(loop.params(state))]))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(script, args, logs: Path, name: str, cache: Path, n: int = 2, own=None):
    """``n`` processes of ``script`` joined through a coordinator on a free
    local port (process i also gets ``own[i]``, where given); stdout and
    stderr of process i in logs/<name><i>.out / .err."""
    port = free_port()
    env = {**os.environ, "DRONEGATES_JAX_CACHE": str(cache)}
    procs = []
    for i in range(n):
        flags = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n), "--process-id", str(i),
                 *(own[i] if own else [])]
        with open(logs / f"{name}{i}.out", "w") as out, open(logs / f"{name}{i}.err", "w") as err:
            procs.append(subprocess.Popen([sys.executable, str(ROOT / script), *args, *flags], stdout=out,
                                          stderr=err, cwd=ROOT, env=env))
    return procs


def wait_all(procs, timeout: float) -> list[int]:
    deadline = time.monotonic() + timeout
    try:
        return [p.wait(timeout=max(deadline - time.monotonic(), 0.1)) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()


def lines(path: Path) -> list[str]:
    """The non-empty lines of a log, less the progress bar's."""
    return [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith(PROGRESS)]


def one_error_line(path: Path) -> str:
    text = path.read_text()
    errors = [ln for ln in lines(path) if ln.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in text and "Check failure" not in text, text[-3000:]
    return errors[0]


def metric_rows(out: Path) -> int:
    path = out / "metrics.csv"
    return len(path.read_text().strip().splitlines()) - 1 if path.exists() else 0


def trainer_steps(out: Path) -> int:
    count = serialization.msgpack_restore((out / "trainer_state.msgpack").read_bytes())["training"]["env_steps"]
    return (int(count["hi"]) << 32) | int(count["lo"])


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("multiprocess")


@pytest.fixture(scope="module")
def cache(work):
    """JAX's compilation cache for the module's processes: $DRONEGATES_JAX_CACHE
    where set (a warm one saves about a minute of the module's ~2.5), else a fresh one."""
    return Path(os.environ.get("DRONEGATES_JAX_CACHE") or work / "cache")


@pytest.fixture(scope="module")
def run(work, cache):
    """The shared 2-process run: 4 epochs, then resumed (two processes) for 4
    more, whose process 1 is killed after the continuation's first checkpoint."""
    out = work / "run"
    codes = wait_all(launch("train.py", [*SMALL, "--out", str(out)], work, "train", cache), timeout=300)
    assert codes == [0, 0], [(work / f"train{i}.err").read_text()[-2000:] for i in (0, 1)]
    trained = {"summary": json.loads((out / "summary.json").read_text()), "steps": trainer_steps(out),
               "rows": metric_rows(out), "trainer_state": (out / "trainer_state.msgpack").read_bytes()}
    procs = launch("train.py", ["--resume", str(out), "--timesteps", str(4 * EPOCH_STEPS)], work, "resumed", cache)
    deadline = time.monotonic() + 300
    while metric_rows(out) <= trained["rows"] or not trainer_steps(out) > trained["steps"]:
        assert time.monotonic() < deadline and procs[0].poll() is None, (work / "resumed0.err").read_text()[-2000:]
        time.sleep(0.05)
    procs[1].send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    survivor = wait_all(procs[:1], timeout=60)[0]
    ended_after = time.monotonic() - t_kill
    procs[1].wait()
    return {"out": out, "logs": work, "trained": trained, "survivor_rc": survivor, "ended_after": ended_after}


@pytest.mark.slow  # two processes that train or sweep
def test_two_processes_write_one_run_folder(run):
    out, logs, trained = run["out"], run["logs"], run["trained"]
    summary, config = trained["summary"], json.loads((out / "config.json").read_text())
    assert config["train"]["processes"] == 2 and summary["processes"] == 2
    assert summary["env_steps"] == trained["steps"] == 4 * EPOCH_STEPS and summary["episodes"] == 64
    assert trained["rows"] == 4 and len(list((out / "snapshots").glob("step_*.msgpack"))) >= 2
    # the trainer state holds both processes' envs (device axis 2 x 1 device, 32 envs each) and keys
    state = serialization.msgpack_restore(trained["trainer_state"])
    assert np.shape(state["key"]) == (2, 2) and np.shape(state["env_state"]["obs"])[:2] == (2, 32)
    assert "process 1 of 2: done" in (logs / "train1.out").read_text()
    for i in (0, 1):  # no runtime chatter, no error
        assert "[Gloo]" not in (logs / f"train{i}.out").read_text()
        assert not lines(logs / f"train{i}.err"), (logs / f"train{i}.err").read_text()


@pytest.mark.slow  # two processes that train or sweep
def test_resumed_with_two_processes_then_a_killed_peer_ends_the_survivor_with_one_line(run):
    out, trained = run["out"], run["trained"]
    assert run["survivor_rc"] == 2
    assert run["ended_after"] < 20, run["ended_after"]  # measured ~1 s: the next gradient all-reduce fails
    line = one_error_line(run["logs"] / "resumed0.err")
    assert line.startswith("error: process 0: another process of the run stopped"), line
    # the continuation restored both processes' state and checkpointed beyond the run's 4 epochs
    steps = trainer_steps(out)
    assert trained["steps"] < steps <= 2 * trained["steps"] and steps % EPOCH_STEPS == 0
    config = json.loads((out / "config.json").read_text())
    assert config["continuations"] == [{"from_env_steps": trained["steps"], "added_env_steps": 4 * EPOCH_STEPS,
                                        "seed": 0, "optimizer_state": "restored"}]


@pytest.mark.slow  # two processes that train or sweep
def test_the_run_folder_loads_and_flies(run):
    loaded = dg.load_run(run["out"])
    assert loaded.config["train"]["processes"] == 2
    result = dg.evaluate(loaded.policy, loaded.env_params, jax.random.PRNGKey(99), 128)  # fresh episodes
    assert result["episodes"] == 128 and result["success_rate"] > 0.3, result


@pytest.mark.slow  # two processes that train or sweep
def test_resume_refuses_another_process_count(run, tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), "--resume", str(run["out"]), "--timesteps", "64"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    errors = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(errors) == 1, res.stderr
    assert "trained as 2 process(es) and resumes only as 2 (--num-processes 2), not 1" in errors[0]


@pytest.mark.slow  # two processes that train or sweep
def test_sweep_over_two_processes_equals_one(run, work, cache):
    grid = ["--sweep", "speed", "--drone-mults", "1", "2", "--gate-mults", "1", "2", "3", "--episodes", "16",
            "--run", str(run["out"])]
    one = subprocess.run([sys.executable, str(ROOT / "eval.py"), *grid, "--out", str(work / "sweep1")],
                         capture_output=True, text=True, cwd=ROOT, timeout=300,
                         env={**os.environ, "DRONEGATES_JAX_CACHE": str(cache)})
    assert one.returncode == 0, one.stderr[-2000:]
    codes = wait_all(launch("eval.py", [*grid, "--out", str(work / "sweep2")], work, "sw", cache), 300)
    assert codes == [0, 0], (work / "sw0.err").read_text()[-2000:]
    a, b = (json.loads((work / d / "sweep_speed.json").read_text()) for d in ("sweep1", "sweep2"))
    assert len(b["cells"]) == 6 and b["cells"] == a["cells"]  # the same keys per cell: every number equal
    assert (work / "sweep1" / "sweep_speed.csv").read_bytes() == (work / "sweep2" / "sweep_speed.csv").read_bytes()
    assert (work / "sweep2" / "sweep_speed.png").is_file()
    assert "process 1 of 2: computed its share of the 6 cells" in (work / "sw1.out").read_text()


@pytest.mark.slow  # two processes that train or sweep
def test_a_killed_coordinator_ends_the_other_process_with_one_line(work, cache):
    """Process 0 runs JAX's coordinator: without it JAX's runtime aborts the
    others itself (exit 134); the relay writes that as one line."""
    procs = launch("train.py", [*SMALL, "--out", str(work / "coordinator-killed")], work, "coord", cache)
    deadline = time.monotonic() + 120
    while "process 1 of 2" not in (work / "coord1.out").read_text():  # both have joined
        assert time.monotonic() < deadline and procs[1].poll() is None, (work / "coord1.err").read_text()
        time.sleep(0.1)
    procs[0].send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    code = wait_all(procs[1:], timeout=60)[0]
    assert time.monotonic() - t_kill < 20
    procs[0].wait()
    assert code != 0
    line = one_error_line(work / "coord1.err")
    assert line.startswith("error: process 1: JAX's distributed runtime ended this process"), line


@pytest.mark.slow  # two processes that train or sweep
def test_two_processes_average_the_gradients_as_one_process_with_two_devices(work):
    """Brax's multi-device PPO (pmap, pmean of the gradients, psum of the
    normaliser) on one process with two devices, against two processes with
    one each, given the same keys: the same parameters, bit for bit."""
    # both sides at XLA's default optimisation: compiled at conftest's faster
    # level 1 the two paths differed in the last bit of 7 of 16 numbers (measured)
    flags = os.environ.get("XLA_FLAGS", "").replace(FAST_COMPILE, "").strip()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TF_CPP_MIN_LOG_LEVEL": "3", "XLA_FLAGS": flags}
    one = subprocess.run([sys.executable, "-c", ALIGNED, "one"], capture_output=True, text=True, timeout=300,
                         env={**env, "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=2"})
    assert one.returncode == 0, one.stderr[-2000:]
    address = f"127.0.0.1:{free_port()}"
    procs = [subprocess.Popen([sys.executable, "-c", ALIGNED, "two", address, str(i)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for i in (0, 1)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    a, b = json.loads(one.stdout.strip().splitlines()[-1]), json.loads(outs[0][0].strip().splitlines()[-1])
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow  # JAX in two fresh processes
def test_processes_started_with_different_flags_exit_2_with_one_line(work, cache):
    procs = launch("train.py", ["--out", str(work / "differ")], work, "differ", cache,
                   own=[["--num-envs", "64"], ["--num-envs", "128"]])
    assert wait_all(procs, timeout=120) == [2, 2]
    for i in (0, 1):
        line = one_error_line(work / f"differ{i}.err")
        assert "the processes were started with different flags (process 0 vs process 1: num_envs: 64 vs 128)" \
            in line, line


@pytest.mark.parametrize("script,flags,needle", [
    ("train.py", ["--coordinator", "127.0.0.1:{port}", "--num-processes", "2", "--process-id", "2"],
     "--process-id 2 is outside 0..1"),
    ("eval.py", ["--coordinator", "127.0.0.1:{port}", "--num-processes", "2", "--process-id", "-1"],
     "--process-id -1 is outside 0..1"),
    ("train.py", ["--coordinator", "127.0.0.1:{port}", "--num-processes", "2"],
     "--coordinator and --num-processes given without --process-id"),
    ("eval.py", ["--process-id", "0"], "--process-id given without --coordinator and --num-processes"),
    ("train.py", ["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "is not HOST:PORT"),
    pytest.param("train.py", ["--coordinator", "127.0.0.1:{port}", "--num-processes", "2", "--process-id", "1",
                              "--connect-timeout", "2"], "no coordinator answered within 2 s",
                 marks=pytest.mark.slow),  # waits out the 2 s connect timeout
])
def test_bad_process_flags_exit_2_with_one_line(script, flags, needle, tmp_path):
    args = [f.format(port=free_port()) for f in flags]
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, str(ROOT / script), *args, "--out", str(tmp_path / "out")],
                         capture_output=True, text=True, cwd=tmp_path, timeout=60)
    errors = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(errors) == 1 and errors[0].startswith("error: "), res.stderr
    assert needle in errors[0], errors[0]
    assert time.monotonic() - t0 < 30  # the unreachable coordinator: bounded by --connect-timeout


def test_coordinator_port_taken_exits_2_with_one_line(tmp_path):
    with socket.socket() as taken:
        taken.bind(("", 0))
        taken.listen()
        port = taken.getsockname()[1]
        res = subprocess.run([sys.executable, str(ROOT / "train.py"), "--coordinator", f"127.0.0.1:{port}",
                              "--num-processes", "2", "--process-id", "0", "--out", str(tmp_path / "out")],
                             capture_output=True, text=True, cwd=tmp_path, timeout=60)
    errors = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(errors) == 1 and f"port {port}, which is taken" in errors[0], res.stderr


@pytest.mark.slow  # JAX in two fresh processes
def test_num_envs_must_divide_over_every_process_device(work, cache):
    procs = launch("train.py", ["--num-envs", "63", "--out", str(work / "odd")], work, "odd", cache)
    assert wait_all(procs, timeout=120) == [2, 2]
    for i in (0, 1):
        line = one_error_line(work / f"odd{i}.err")
        assert "--num-envs 63 must be a multiple of the 2 devices (2 processes x 1)" in line, line
    assert not (work / "odd").exists() or not any((work / "odd").iterdir())
