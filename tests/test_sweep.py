"""d2c sweep without a cluster: the sweep file's checks, the job function, a local Ray instance.

The two-node cluster tests (bit-identical policies, killed driver, killed worker)
are in test_sweep_cluster.py.
"""

from __future__ import annotations

import json
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import PENDULUM_TOML, PENDULUM_XML, cli_env, d2c, png_size

from d2c.sweep import load_sweep
from d2c.sweep.job import SWEEP_ID_FILE, publish_files, read_log, run_job
from d2c.sweep.runner import job_spec, plan
from d2c.train import TrainConfig, train_to_dir

GOOD = """[grid]
task = ["pendulum", "task.toml"]
method = ["ilqr"]
seed = [0, 1]
[train]
threads = 1
[evaluate]
noise = "0:0.5:0.25"
runs = 5
"""


def policy(run: Path) -> dict[str, np.ndarray]:
    with np.load(run / "policy.npz") as z:
        return {k: z[k] for k in z.files}


def assert_same_policy(a: Path, b: Path) -> None:
    pa, pb = policy(a), policy(b)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert np.array_equal(pa[k], pb[k]), k  # bit for bit (no NaN in a policy)


def serial_train(task_arg: str, out: Path, **options) -> Path:
    """What `d2c train TASK --out OUT ...` does, with the default (all-core) threads."""
    from d2c.taskfile import load_task

    train_to_dir(load_task(task_arg), TrainConfig(task=task_arg, **options), out)
    return out


@pytest.fixture
def sweep_dir(tmp_path: Path) -> Path:
    (tmp_path / "pendulum.xml").write_text(PENDULUM_XML)
    (tmp_path / "task.toml").write_text(PENDULUM_TOML)
    (tmp_path / "sweep.toml").write_text(GOOD)
    return tmp_path


@pytest.fixture
def ray_env():
    """The CLI's environment with a Ray token and temp folder of its own (~/.ray, /tmp/ray untouched)."""
    root = Path(tempfile.mkdtemp(prefix="d2cr-", dir="/tmp"))  # short: Ray's socket paths live under it
    token = root / "token"
    token.write_text(secrets.token_hex(32))
    env = cli_env()
    env.update(RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0", RAY_TMPDIR=str(root))
    env.pop("RAY_ADDRESS", None)
    yield env
    shutil.rmtree(root, ignore_errors=True)


# ------------------------------------------------------------- the sweep file
BAD = [
    ("[grid]\nmehtod = ['ilqr']\ntask = ['pendulum']\n", "[grid]: unknown key 'mehtod'; did you mean 'method'"),
    ("[grid]\ntask = ['pendulum']\nseed = []\n", "[grid] seed is an empty list, so the grid has no jobs"),
    ("[grid]\ntask = []\n", "[grid] task is an empty list"),
    ("[grid]\ntask = ['pendulm']\n", "unknown task 'pendulm'; did you mean 'pendulum'"),
    ("[grid]\ntask = ['pendulum']\n[train]\nmax_iteration = 5\n",
     "[train]: unknown key 'max_iteration'; did you mean 'max_iterations'"),
    ("[grid]\ntask = ['pendulum']\n[train]\nthreads = 0\n", "[train] threads must be a whole number >= 1, got 0"),
    ("[grid]\ntask = ['pendulum']\n[train]\nthreads = '2'\n", "[train] threads must be a whole number >= 1, got '2'"),
    ("[grid]\ntask = ['pendulum']\n[train]\nseed = 3\n", "[train] seed is a grid key; list it in [grid]"),
    ("[grid]\ntask = ['pendulum']\n[train]\nresume = true\n", "[train] resume is not a sweep option"),
    ("[grid]\ntask = ['pendulum']\n[train]\nlearning_rate = 0.1\n", "learning_rate is a gd option"),
    ("[grid]\ntask = ['pendulum']\nmethod = ['ilqr', 'ddp']\n", "unknown method 'ddp'"),
    ("[grid]\ntask = ['pendulum']\n[train]\nstarts = 0\n", "[train] starts must be a whole number >= 1, got 0"),
    ("[grid]\ntask = ['pendulum']\n[train]\nwarm_start = 'cmaes'\n",
     "[train] warm_start must be one of auto, none, unwrap, cem, grow, got 'cmaes'"),
    ("[grid]\ntask = ['pendulum']\n[train]\nmomentum = -1\n", "[train] momentum must be a number in [0, 100]"),
    ("[grid]\ntask = ['pendulum']\nmethod = ['gd']\n[train]\nmomentum = 2\n", "momentum is an iLQR option"),
    # was accepted here and failed in every job (d2c train's --id-sigma is in (0, 1])
    ("[grid]\ntask = ['pendulum']\n[train]\nid_sigma = 2\n", "[train] id_sigma must be a number in (0, 1], got 2"),
    ("[grid]\ntask = ['pendulum']\nseed = [1, 1]\n", "[grid] seed lists 1 twice"),
    ("[grid]\ntask = ['pendulum']\nseed = [-1]\n", "[grid] seed must be a whole number >= 0, got -1"),
    ("[grid]\ntask = ['missing.toml']\n", "task file"),
    ("[grid]\ntask = ['pendulum', 'task.toml', 'again/task.toml']\n", "are the same task named 'my-pendulum'"),
    ("[gird]\ntask = ['pendulum']\n", "unknown table 'gird'; did you mean 'grid'"),
    ("task = ['pendulum']\n", "task belongs in the [grid] table"),
    ("[train]\nthreads = 1\n", "no [grid] table"),
    ("[grid]\ntask = ['pendulum']\n[evaluate]\nnoise = '1:0:0.1'\n",
     "[evaluate] noise: '1:0:0.1' is not START:STOP:STEP"),
    ("[grid]\ntask = ['pendulum']\n[evaluate]\nthreads = 2\n", "set threads once, in [train]"),
    ("[grid]\ntask = ['pendulum']\n[evaluate]\nrun = 5\n", "did you mean 'runs'"),
    ("[grid\ntask = ['pendulum']\n", "TOML syntax error"),
]


@pytest.mark.parametrize("text,message", BAD, ids=[m[:40] for _, m in BAD])
def test_bad_sweep_files_are_one_line_errors(sweep_dir: Path, text: str, message: str) -> None:
    (sweep_dir / "again").mkdir()
    (sweep_dir / "again" / "pendulum.xml").write_text(PENDULUM_XML)
    (sweep_dir / "again" / "task.toml").write_text(PENDULUM_TOML)
    (sweep_dir / "bad.toml").write_text(text)
    with pytest.raises(ValueError) as info:
        load_sweep(sweep_dir / "bad.toml")
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_the_cli_refuses_a_bad_sweep_file_before_ray_is_even_imported(sweep_dir: Path) -> None:
    (sweep_dir / "bad.toml").write_text("[grid]\ntask = ['pendulum']\nseed = []\n")
    # ray made unimportable: a sweep file error must come first, and nothing may be written
    code = "import sys; sys.modules['ray'] = None; from d2c.cli import main; main(sys.argv[1:])"
    r = subprocess.run([sys.executable, "-c", code, "sweep", "bad.toml", "--out", "out"], cwd=sweep_dir,
                       env=cli_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("d2c: error: bad.toml: [grid] seed is an empty list")
    assert not (sweep_dir / "out").exists()


def test_without_ray_the_command_says_how_to_install_it(sweep_dir: Path) -> None:
    code = "import sys; sys.modules['ray'] = None; from d2c.cli import main; main(sys.argv[1:])"
    r = subprocess.run([sys.executable, "-c", code, "sweep", "sweep.toml", "--out", "out"], cwd=sweep_dir,
                       env=cli_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr == ('d2c: error: d2c sweep runs its jobs on Ray, which is not installed; '
                        'pip install "d2c[distributed]"\n')
    assert not (sweep_dir / "out").exists()


def test_out_must_be_new_empty_or_a_sweep_folder(sweep_dir: Path) -> None:
    (sweep_dir / "file").write_text("x")
    (sweep_dir / "other").mkdir()
    (sweep_dir / "other" / "notes.txt").write_text("mine")
    for out, message in (("file", "is a file"), ("other", "is not a d2c sweep folder")):
        r = d2c("sweep", "sweep.toml", "--out", out, cwd=sweep_dir)
        assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert (sweep_dir / "other" / "notes.txt").read_text() == "mine"
    r = d2c("sweep", "sweep.toml", "--out", "o2", "--cpus", "2", "--address", "127.0.0.1:1", cwd=sweep_dir)
    assert r.returncode == 2 and "--cpus sizes a local Ray instance" in r.stderr


def test_an_address_where_nothing_listens_fails_fast(sweep_dir: Path, ray_env: dict[str, str]) -> None:
    pytest.importorskip("ray")
    with socket.socket() as sock:  # a port that was free a moment ago
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "d2c.cli", "sweep", "sweep.toml", "--out", "out", "--address",
                        f"127.0.0.1:{port}"], cwd=sweep_dir, env=ray_env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "cannot connect to the Ray cluster" in r.stderr and "nothing answers at" in r.stderr
    assert time.monotonic() - t0 < 60  # not ray.init's minutes of retries
    assert not (sweep_dir / "out").exists()


def test_the_grid_names_and_commands_of_the_jobs(sweep_dir: Path) -> None:
    sweep = load_sweep(sweep_dir / "sweep.toml")
    assert [j.name for j in sweep.jobs] == ["pendulum-ilqr-s0", "pendulum-ilqr-s1", "my-pendulum-ilqr-s0",
                                            "my-pendulum-ilqr-s1"]
    job = sweep.jobs[2]
    assert job.task.arg == str(sweep_dir / "task.toml")  # relative to the sweep file, not the cwd
    train, evaluate = job.commands(sweep.train, sweep.evaluate, Path("R"))
    assert train == f"d2c train {sweep_dir / 'task.toml'} --out R --method ilqr --seed 0 --threads 1"
    assert evaluate == "d2c evaluate R --noise 0:0.5:0.25 --runs 5 --seed 0 --threads 1"
    assert sweep.evaluate.levels == [0.0, 0.25, 0.5]


def test_starts_warm_start_and_momentum_reach_every_job_and_its_command(sweep_dir: Path) -> None:
    (sweep_dir / "s.toml").write_text("[grid]\ntask = ['cartpole']\nmethod = ['ilqr', 'gd']\n"
                                     "[train]\nstarts = 1\nwarm_start = 'none'\nmomentum = 0\n")
    sweep = load_sweep(sweep_dir / "s.toml")
    ilqr_job, gd_job = sweep.jobs
    assert (ilqr_job.config(sweep.train).starts, ilqr_job.config(sweep.train).warm_start,
            ilqr_job.config(sweep.train).momentum) == (1, "none", 0.0)
    assert gd_job.config(sweep.train).momentum is None  # an iLQR option: the gd job runs without it
    assert ilqr_job.commands(sweep.train, None, Path("R")) == [
        "d2c train cartpole --out R --method ilqr --seed 0 --threads 1 --starts 1 --momentum 0.0 --warm-start none"]
    assert gd_job.commands(sweep.train, None, Path("R")) == [
        "d2c train cartpole --out R --method gd --seed 0 --threads 1 --starts 1 --warm-start none"]
    # the job trains what its command line trains
    out = sweep_dir / "out"
    (out / "runs").mkdir(parents=True)
    (out / SWEEP_ID_FILE).write_text("tok\n")
    record = run_job(job_spec(ilqr_job, sweep, out, "tok", "train"))
    assert record["status"] == "finished", record
    ref = serial_train("cartpole", sweep_dir / "ref", seed=0, starts=1, warm_start="none", momentum=0.0)
    assert_same_policy(out / "runs" / ilqr_job.name, ref)
    default = serial_train("cartpole", sweep_dir / "default", seed=0, starts=1, warm_start="none")
    summary = json.loads((out / "runs" / ilqr_job.name / "summary.json").read_text())
    assert summary["config"]["momentum"] == 0.0 and summary["config"]["starts"] == 1
    # momentum 0 turned the default's (2) off
    assert summary["rollouts"] != json.loads((default / "summary.json").read_text())["rollouts"]


# ------------------------------------------------------------- one job, no Ray
def test_a_job_on_a_node_that_does_not_see_the_sweep_folder_sends_its_files_back(sweep_dir: Path,
                                                                                monkeypatch) -> None:
    node_tmp = sweep_dir / "node-tmp"  # the node's own temporary folder
    node_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(node_tmp))
    sweep = load_sweep(sweep_dir / "sweep.toml")
    job = sweep.jobs[2]
    out = sweep_dir / "out"
    (out / "runs").mkdir(parents=True)
    (out / SWEEP_ID_FILE).write_text("another-sweep\n")  # not this token: as on a node without DIR
    spec = job_spec(job, sweep, out, "t" + secrets.token_hex(4), "train")
    record = run_job(spec)
    assert record["status"] == "finished" and record["shared"] is False, record
    assert not (out / "runs" / job.name).exists()  # written on the node, not here
    assert list(node_tmp.iterdir()) == []  # and nothing left behind there
    assert {"policy.npz", "model.xml", "task.json", "summary.json", "evaluation.json"} <= set(record["files"])
    publish_files(record["files"], out / "runs" / job.name)
    ref = serial_train(str(sweep_dir / "task.toml"), sweep_dir / "ref", method="ilqr", seed=0)
    assert_same_policy(out / "runs" / job.name, ref)


def test_a_job_that_fails_returns_its_one_line_error(sweep_dir: Path) -> None:
    (sweep_dir / "s.toml").write_text("[grid]\ntask = ['cartpole']\n[train]\nid_samples = 4\n")
    sweep = load_sweep(sweep_dir / "s.toml")
    out = sweep_dir / "out"
    (out / "runs").mkdir(parents=True)
    (out / SWEEP_ID_FILE).write_text("tok\n")
    record = run_job(job_spec(sweep.jobs[0], sweep, out, "tok", "train"))
    assert record["status"] == "failed"
    assert record["error"].startswith("4 samples cannot determine A_t, B_t") and "\n" not in record["error"]
    events = [e["event"] for e in read_log(out / "runs" / "cartpole-ilqr-s0.log")]
    assert events == ["start", "failed", "end"]
    assert not (out / "runs" / "cartpole-ilqr-s0").exists()  # no half-written run


# ------------------------------------------------------------- a local Ray instance
@pytest.mark.xdist_group("ray")  # the worker that runs every test that starts Ray (see test_sweep_cluster)
def test_a_local_sweep_trains_evaluates_records_and_skips_what_is_done(sweep_dir: Path,
                                                                     ray_env: dict[str, str]) -> None:
    pytest.importorskip("ray")
    # The workers run this checkout's source, like the CLI tests: warm its numba cache the same way
    # (the test process may import an installed copy, whose cache is another one).
    r = d2c("train", "pendulum", "--out", "warm", "--max-iterations", "2", "-q", cwd=sweep_dir)
    assert r.returncode == 0, r.stderr
    text = GOOD.replace('task = ["pendulum", "task.toml"]', 'task = ["pendulum", "task.toml", "cartpole"]')
    # 4 perturbations per step: enough for the pendulums (nx + nu = 3), too few for the cart-pole (5)
    (sweep_dir / "sweep.toml").write_text(text.replace("threads = 1", "threads = 1\nid_samples = 4"))
    refs = {}  # first, so numba's cache is warm and a worker that compiled would show
    for arg, name in (("pendulum", "pendulum"), (str(sweep_dir / "task.toml"), "my-pendulum")):
        for seed in (0, 1):
            refs[f"{name}-ilqr-s{seed}"] = serial_train(arg, sweep_dir / f"ref-{name}-{seed}", seed=seed, id_samples=4)

    env = ray_env
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "d2c.cli", "sweep", "sweep.toml", "--out", "out", "--cpus", "2", "-q"],
                       cwd=sweep_dir, env=env, capture_output=True, text=True, timeout=300)
    wall = time.monotonic() - t0
    assert r.returncode == 1, r.stderr  # two jobs failed, the sweep went on
    assert r.stderr.strip().splitlines()[-1].startswith(
        "d2c: error: 2 of 6 jobs failed (first: cartpole-ilqr-s0: 4 samples cannot determine A_t, B_t")
    out = sweep_dir / "out"
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["counts"] == {"finished": 4, "failed": 2, "pending": 0, "reused": 0}
    assert doc["address"] == "local" and doc["cluster_cpus"] == 2
    assert 0 < doc["wall_seconds"] <= wall
    assert doc["job_seconds"] == pytest.approx(sum(j["seconds"] for j in doc["jobs"]))
    by_name = {j["name"]: j for j in doc["jobs"]}
    for name, ref in refs.items():
        job = by_name[name]
        assert job["status"] == "finished" and job["shared"] is True
        assert_same_policy(out / job["run_dir"], ref)  # 1 thread in the sweep, all cores serially
        assert job["numba"]["compiled"] == 0 and job["numba"]["cache_hits"] > 0  # the kernels came from the cache
        assert job["threads_used"] == {"numba": 1, "blas": 1}  # capped to the job's one CPU
        assert job["summary"]["final_cost"] == json.loads((ref / "summary.json").read_text())["final_cost"]
        assert [e["noise"] for e in job["evaluation"]["levels"]] == [0.0, 0.25, 0.5]
    assert "cannot determine" in by_name["cartpole-ilqr-s1"]["error"]

    # The recorded commands are the job: run them and get the same files.
    job = by_name["my-pendulum-ilqr-s1"]
    train_cmd, eval_cmd = (c.replace(str(out / job["run_dir"]), str(sweep_dir / "cli")) for c in job["commands"])
    for cmd in (train_cmd, eval_cmd):
        rr = d2c(*cmd.split()[1:], cwd=sweep_dir)
        assert rr.returncode == 0, rr.stderr
    assert_same_policy(sweep_dir / "cli", out / job["run_dir"])
    assert json.loads((sweep_dir / "cli" / "evaluation.json").read_text()) == job["evaluation"]

    md = (out / "sweep.md").read_text()
    assert "| pendulum | ilqr | 2/2 |" in md and "| cartpole | ilqr | 0/2 |" in md and "## Failed jobs" in md
    for task in ("pendulum", "my-pendulum"):
        png_size(out / f"noise-{task}.png")

    # Rerun without the cart-pole: nothing left to do, so no Ray and nothing retrained.
    mtimes = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/policy.npz")}
    (sweep_dir / "sweep.toml").write_text(text.replace("threads = 1", "threads = 1\nid_samples = 4")
                                          .replace(', "cartpole"', ""))
    r = subprocess.run([sys.executable, "-m", "d2c.cli", "sweep", "sweep.toml", "--out", "out", "-q"],
                       cwd=sweep_dir, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "4 jobs: 4 finished (4 already were), 0 failed" in r.stdout
    assert mtimes == {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/policy.npz")}
    for name in refs:
        assert [e["event"] for e in read_log(out / "runs" / f"{name}.log")].count("start") == 1
    doc = json.loads((out / "sweep.json").read_text())
    assert len(doc["invocations"]) == 2 and doc["jobs_run"] == 0
    assert all(j["reused"] and j["seconds"] > 0 for j in doc["jobs"])  # the first invocation's timing kept

    # A finished run is not reused under other options.
    (sweep_dir / "sweep.toml").write_text((sweep_dir / "sweep.toml").read_text().replace("id_samples = 4",
                                                                                       "id_samples = 5"))
    r = d2c("sweep", "sweep.toml", "--out", "out", cwd=sweep_dir)
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "was trained with id_samples = 4, the sweep file now says 5" in r.stderr


def test_plan_resumes_from_a_checkpoint_and_reevaluates_changed_settings(sweep_dir: Path) -> None:
    sweep = load_sweep(sweep_dir / "sweep.toml")
    out = sweep_dir / "out"
    jobs = sweep.jobs
    serial_train("pendulum", out / "runs" / jobs[0].name, seed=0, threads=1)  # finished, never evaluated
    (out / "runs" / jobs[1].name).mkdir(parents=True)
    (out / "runs" / jobs[1].name / "checkpoint.npz").write_bytes(b"")  # interrupted
    assert plan(sweep, out) == {jobs[0].name: "evaluate", jobs[1].name: "resume", jobs[2].name: "train",
                                jobs[3].name: "train"}


def test_the_paper_sweep_file_is_valid() -> None:
    sweep = load_sweep(Path(__file__).resolve().parents[1] / "benchmarks" / "sweep-paper.toml")
    assert len(sweep.jobs) == 20 and {j.task.name for j in sweep.jobs} == {"pendulum", "cartpole", "swimmer3",
                                                                           "swimmer6"}
    assert len(sweep.evaluate.levels) == 21 and sweep.evaluate.runs == 100
