"""PPO training through its real Hydra entry point (``python -m inspection.train``), checkpoints, load_policy."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from inspection import CONFIG_DIR
from inspection.checkpoint import CHECKPOINT_NAME, load_checkpoint, load_policy, save_checkpoint
from inspection.runs import STOPPED_STATUS, WRITE_FAILED_STATUS
from inspection.factory import make_env
from inspection.networks import DeterministicPolicy
from inspection.rollout import evaluate
from inspection.ppo import update_kl_coeff
from inspection.trainer import ConfigError, validate

pytestmark = pytest.mark.integration  # the entry points, run as a user runs them (README: test tiers)

REPO = Path(__file__).resolve().parents[1]
CONF = CONFIG_DIR
QUIET = ["progress=false", "num_threads=1"]


def run_train(*args: str, timeout: float = 300, check: bool = True, cwd: Path = REPO) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "inspection.train", *args], cwd=cwd, env=env,
                            capture_output=True, text=True, timeout=timeout)
    if check and result.returncode != 0:
        raise AssertionError(f"training failed ({result.returncode}):\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    return result


def scalars(run_dir: Path) -> EventAccumulator:
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    return events


def first_iteration_losses(run_dir: Path) -> list[float]:
    events = scalars(run_dir)
    return [events.Scalars(tag)[0].value for tag in ("loss/objective", "loss/critic", "train/kl", "train/clip_fraction")]


# ------------------------------------------------------------- a paper-preset run
STEPS, ITERATIONS = 6000, 4  # the paper preset's batch is 1500 steps


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """``+obs=all seed=3`` with the paper preset for four iterations (the 30k-step run of the issue: slow tier)."""
    run_dir = tmp_path_factory.mktemp("train") / "run"
    result = run_train("+obs=all", "seed=3", f"train.total_steps={STEPS}", "train.eval_episodes=5",
                       f"hydra.run.dir={run_dir}", *QUIET)
    return run_dir, result, None


def test_paper_preset_run_finishes_with_checkpoint_and_events(trained_run):
    run_dir, result, _ = trained_run
    assert f"done: {STEPS} steps, {ITERATIONS} iterations" in result.stdout
    assert "deterministic eval over 5 episodes" in result.stdout
    checkpoint = load_checkpoint(run_dir)
    assert checkpoint["collected_steps"] == STEPS and checkpoint["iteration"] == ITERATIONS and checkpoint["finished"]
    assert checkpoint["obs"] == "all" and checkpoint["config"]["seed"] == 3
    assert checkpoint["choices"] == {"obs": "all", "env": "paper", "rta": "off", "lab_noise": "off", "ppo": "paper",
                                     "team": "none", "learn": "env", "sac": "default"}
    assert checkpoint["num_deputies"] is None  # one deputy
    assert {"optimizer", "kl_coeff", "rng", "value", "observation_scale"} <= checkpoint.keys()
    assert list(run_dir.glob("events.out.tfevents.*"))
    assert (run_dir / ".hydra" / "config.yaml").is_file()


@pytest.mark.slow
def test_paper_preset_30k_steps_finishes_with_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    result = run_train("+obs=all", "seed=3", "train.total_steps=30000", "train.eval_episodes=5",
                       f"hydra.run.dir={run_dir}", *QUIET)
    assert "done: 30000 steps, 20 iterations" in result.stdout
    checkpoint = load_checkpoint(run_dir)
    assert checkpoint["collected_steps"] == 30000 and checkpoint["iteration"] == 20 and checkpoint["finished"]


def test_event_files_hold_the_documented_tags(trained_run):
    run_dir, _, _ = trained_run
    events = scalars(run_dir)
    tags = set(events.Tags()["scalars"])
    expected = {
        "episode/reward", "episode/return", "episode/num_inspected", "episode/delta_v", "episode/success",
        "episode/length", "episode/count", "loss/objective", "loss/critic", "loss/kl_penalty", "loss/total",
        "train/kl", "train/kl_coeff", "train/clip_fraction", "train/explained_variance",
        "train/value_clip_fraction", "train/learning_rate", "train/action_std", "perf/env_steps_per_s",
        "perf/steps_per_s", "train_eval/mean/reward", "train_eval/mean/num_inspected", "train_eval/mean/delta_v",
        "train_eval/mean/success", "train_eval/episode/reward", "train_eval/episode/success",
    }
    assert expected <= tags, sorted(expected - tags)
    # the end-of-training evaluation never shares a prefix with inspection.evaluate's (evaluation/...)
    assert not [t for t in tags if t.startswith(("eval/", "evaluation/"))], sorted(tags)
    assert 1 <= len(events.Scalars("episode/reward")) <= ITERATIONS
    assert len(events.Scalars("train/kl")) == ITERATIONS
    assert events.Scalars("train/kl")[-1].step == STEPS
    assert events.Scalars("train/kl_coeff")[0].value == pytest.approx(0.2)
    assert events.Scalars("train/learning_rate")[0].value == pytest.approx(5e-5)
    assert events.PluginTagToContent("hparams")  # the HPARAMS tab's experiment and session


def test_end_of_training_evaluation_is_a_series_over_its_episodes(trained_run):
    """train_eval/episode/* has one point per episode (step = episode index), train_eval/mean/* their running
    mean, whose last point is the mean the log prints; the distributions are histograms."""
    run_dir, result, _ = trained_run
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "histograms": 0}).Reload()
    for key in ("reward", "num_inspected", "delta_v", "success", "length"):
        episodes = events.Scalars(f"train_eval/episode/{key}")
        means = events.Scalars(f"train_eval/mean/{key}")
        assert [e.step for e in episodes] == [0, 1, 2, 3, 4] == [e.step for e in means]
        values = [e.value for e in episodes]
        for i, mean in enumerate(means):
            assert mean.value == pytest.approx(sum(values[: i + 1]) / (i + 1), rel=1e-5, abs=1e-6)
    assert {f"train_eval_distribution/{key}" for key in ("reward", "num_inspected", "delta_v")} \
        <= set(events.Tags()["histograms"])
    printed = float(result.stdout.split("deterministic eval over 5 episodes: reward ")[1].split()[0])
    assert events.Scalars("train_eval/mean/reward")[-1].value == pytest.approx(printed, abs=0.006)


def test_hparams_row_holds_the_preset_a_short_trial_id_and_both_evaluations(trained_run):
    from tensorboard.plugins.custom_scalar import layout_pb2
    from tensorboard.plugins.hparams import plugin_data_pb2

    from inspection.tensorboard import HPARAMS_METRICS

    run_dir, _, _ = trained_run
    events = scalars(run_dir)
    content = events.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
    assert start.group_name == "all s3 paper"  # the HParams trial id
    hp = start.hparams
    assert (hp["name"].string_value, hp["obs"].string_value, hp["preset"].string_value) == ("all s3 paper", "all", "paper")
    assert (hp["env"].string_value, hp["rta"].string_value, int(hp["seed"].number_value)) == ("paper", "off", 3)
    assert hp["learn"].string_value == "env"  # how it learned with the filter: a column of the study's comparison
    experiment = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    metrics = [m.name.tag for m in experiment.metric_infos]
    assert metrics == list(HPARAMS_METRICS)
    assert {"evaluation/rta_off/mean/reward", "evaluation/rta_on/mean/reward", "train_eval/mean/reward"} <= set(metrics)
    assert all(m.name.group == "" for m in experiment.metric_infos)  # looked up in the run folder itself
    assert {m.display_name for m in experiment.metric_infos} >= {"eval RTA off: reward", "train_eval: n_p"}
    shown = {h.name for h in experiment.hparam_infos if h.differs}
    assert shown == {"obs", "seed", "preset", "env", "rta", "learn"}
    # the train_eval metric columns have values in this run
    tags = set(events.Tags()["scalars"])
    assert {m for m in metrics if m.startswith("train_eval/")} <= tags
    layout = layout_pb2.Layout.FromString(events.Tensors("custom_scalars__config__")[0].tensor_proto.string_val[0])
    regexes = [r for c in layout.category for chart in c.chart for r in chart.multiline.tag]
    assert "^episode/reward$" in regexes and "^evaluation/rta_off/mean/reward$" in regexes


def test_load_policy_gives_the_deterministic_mean(trained_run):
    run_dir, _, _ = trained_run
    policy = load_policy(run_dir, obs="all")
    assert isinstance(policy, DeterministicPolicy)
    assert (policy.obs, policy.sun_angle_obs, policy.observation_size) == ("all", "wrapped", 11)
    assert policy.metadata["collected_steps"] == STEPS and policy.config["seed"] == 3
    assert policy.composition.env["crash_radius"] == 10.0 and not policy.composition.enabled("rta")
    observation = torch.randn(7, 11)
    action = policy(observation)
    assert action.shape == (7, 3) and action.dtype == torch.float32 and not action.requires_grad
    assert action.abs().max() <= 1.0
    raw = policy.network(observation)[:, :3].clamp(-1, 1)
    torch.testing.assert_close(action, raw)
    assert load_policy(run_dir / "checkpoints" / CHECKPOINT_NAME).metadata["iteration"] == ITERATIONS
    env = policy.composition.replace({"max_steps": 20}).build(3, seed=0)
    metrics = evaluate(policy, env)
    assert metrics["length"].max() <= 20 and set(metrics) >= {"reward", "num_inspected", "delta_v", "success"}


def test_load_policy_errors(trained_run, tmp_path):
    run_dir, _, _ = trained_run
    with pytest.raises(ValueError, match="obs='all'.*asked for obs='none'"):
        load_policy(run_dir, obs="none")
    with pytest.raises(ValueError, match="11 inputs"):
        load_policy(run_dir)(torch.zeros(2, 6))
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        load_policy(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="no checkpoint in"):
        load_policy(tmp_path)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes((run_dir / "checkpoints" / CHECKPOINT_NAME).read_bytes()[:5000])
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_policy(corrupt)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="not an inspection-ppo checkpoint"):
        load_policy(foreign)


def test_a_random_bytes_checkpoint_is_a_clear_error_that_never_advises_weights_only_false(tmp_path):
    path = tmp_path / "random.pt"
    path.write_bytes(bytes(range(256)) * 16)
    with pytest.raises(ValueError, match="is not a readable checkpoint: corrupt, truncated or not written by "
                                         "inspection.train \\(UnpicklingError") as error:
        load_checkpoint(path)
    assert "weights_only" not in str(error.value)
    assert error.value.__cause__ is None and error.value.__suppress_context__  # torch's advice is not chained either


def test_checkpoint_write_is_atomic(tmp_path):
    path = save_checkpoint(tmp_path / "a" / "c.pt", {"x": torch.ones(2)})
    assert torch.load(path, weights_only=True)["x"].sum() == 2
    assert [p.name for p in path.parent.iterdir()] == ["c.pt"]  # no temporary left behind


# ------------------------------------------------------------ determinism
@pytest.mark.slow
def test_same_seed_same_first_iteration_losses_other_seed_differs(tmp_path):
    sweep = tmp_path / "sweep"
    run_train("-m", "+obs=none", "seed=0,1", "train.total_steps=1500", "train.eval_episodes=0",
              f"hydra.sweep.dir={sweep}", "hydra.sweep.subdir=seed${seed}", *QUIET)
    run_train("+obs=none", "seed=0", "train.total_steps=1500", "train.eval_episodes=0",
              f"hydra.run.dir={tmp_path / 'again'}", *QUIET)
    seed0, seed1 = first_iteration_losses(sweep / "seed0"), first_iteration_losses(sweep / "seed1")
    again = first_iteration_losses(tmp_path / "again")
    assert seed0 == again
    assert seed0 != seed1
    first = load_checkpoint(sweep / "seed0")["state_dict"]
    second = load_checkpoint(tmp_path / "again")["state_dict"]
    assert all(torch.equal(first[k], second[k]) for k in first)


# ------------------------------------------------------- printed commands
def run_printed(command: str, cwd: Path, *extra: str) -> subprocess.CompletedProcess:
    """A command as training printed it, pasted into a shell (unquoted) with ``extra`` arguments after it."""
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    assert command.startswith("python -m inspection.") and "'" not in command and '"' not in command, command
    result = subprocess.run(" ".join([command, *extra]), shell=True, cwd=cwd, env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, f"{command}:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def printed_command(output: str, after: str) -> str:
    line = next(line for line in output.splitlines() if after in line)
    return line.split(after, 1)[1].strip()


@pytest.mark.slow
def test_the_printed_folder_pastes_into_evaluate_and_resume(tmp_path):
    """Default folder names (no hydra.run.dir): the commands training prints work when pasted as they are."""
    stopped = run_train("+obs=none", "seed=3", "train.total_steps=3000", "train.checkpoint_every=1",
                        "train.stop_after_iterations=1", "train.eval_episodes=0", *QUIET, cwd=tmp_path)
    (run_dir,) = (tmp_path / "outputs" / "train").glob("*/*")
    # budget and bookkeeping overrides stay out of the name (they are in .hydra/overrides.yaml)
    assert re.fullmatch(r"\d\d-\d\d-\d\d-[0-9a-f]{6}_obs-none_seed-3", run_dir.name)
    resume = printed_command(stopped.stdout, "continue with: ")
    assert resume == f"python -m inspection.train train.resume={run_dir.relative_to(tmp_path)}"
    resumed = run_printed(resume, tmp_path, *QUIET)
    assert "done: 3000 steps, 2 iterations" in resumed.stdout
    evaluate = printed_command(resumed.stdout, "evaluate with: ")
    assert evaluate == f"python -m inspection.evaluate run={run_dir.relative_to(tmp_path)}"
    run_printed(evaluate, tmp_path, "episodes=2", "max_steps=20", "figures=false", "export=false", "progress=false")
    assert (run_dir / "evaluation" / "metrics.json").is_file()


def launch(module: str, *args: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", module, *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def test_two_identical_launches_at_once_get_a_folder_each(tmp_path):
    args = ["+obs=none", "seed=0", "train.total_steps=1500", "train.eval_episodes=0", *QUIET]
    processes = [launch("inspection.train", *args, cwd=tmp_path) for _ in range(2)]
    outputs = [p.communicate(timeout=300)[0] for p in processes]
    assert [p.returncode for p in processes] == [0, 0], outputs
    folders = sorted((tmp_path / "outputs" / "train").glob("*/*"))
    assert len(folders) == 2, folders
    for folder in folders:
        assert load_checkpoint(folder)["finished"] and len(list(folder.glob("events.out.tfevents.*"))) == 1
        assert sum(f"run {folder.relative_to(tmp_path)}:" in out for out in outputs) == 1


# ----------------------------------------------------------------- resume
def run_command(*args: str) -> tuple[int | None, str]:
    """``python -m inspection.train`` with a command line: (exit code, stdout + stderr). In a process of its own:
    an in-process Hydra job reconfigures this process's logging onto streams that later tests close."""
    result = run_train(*args, check=False)
    return result.returncode, result.stdout + result.stderr


def test_resume_after_an_interruption_ends_with_the_full_step_count(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    stopped = run_train("+obs=none", "seed=2", "train.total_steps=6000", "train.checkpoint_every=1",
                        "train.stop_after_iterations=2", "train.eval_episodes=0", f"hydra.run.dir={run_dir}", *QUIET)
    assert "stopped after iteration 2" in stopped.stdout and "done:" not in stopped.stdout
    checkpoint = load_checkpoint(run_dir)
    assert (checkpoint["collected_steps"], checkpoint["iteration"], checkpoint["finished"]) == (3000, 2, False)
    record = (run_dir / ".hydra" / "config.yaml").read_text()

    code, output = run_command(f"train.resume={run_dir}", "seed=5")
    assert code not in (0, None) and "may be given, got 'seed=5'" in output
    code, output = run_command(f"train.resume={run_dir}", "train.total_steps=1500")
    assert code not in (0, None)
    assert f"train.total_steps=1500 is below the 3000 steps {str(run_dir)!r} has already collected" in output
    assert load_checkpoint(run_dir)["collected_steps"] == 3000
    assert [p.name for p in (run_dir / ".hydra").iterdir() if p.is_dir()] == []  # refused launches leave no record

    resumed = run_train(f"train.resume={run_dir}", *QUIET)  # no hydra.run.dir: the run's own folder
    assert "resuming" in resumed.stdout and "done: 6000 steps, 4 iterations" in resumed.stdout
    checkpoint = load_checkpoint(run_dir)
    assert (checkpoint["collected_steps"], checkpoint["iteration"], checkpoint["finished"]) == (6000, 4, True)
    assert checkpoint["config"]["seed"] == 2
    steps = [event.step for event in scalars(run_dir).Scalars("train/kl")]
    assert steps == [1500, 3000, 4500, 6000]
    # the run's own log holds the whole story; its .hydra keeps the original config and records the resume
    log = (run_dir / "train.log").read_text()
    assert log.index("stopped after iteration 2") < log.index("resuming") < log.index("done: 6000 steps")
    assert (run_dir / ".hydra" / "config.yaml").read_text() == record
    (resume_record,) = (run_dir / ".hydra").glob("resume-*")
    assert f"train.resume={run_dir}" in (resume_record / "overrides.yaml").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no stray folder beside it


def test_a_resumed_act3_run_keeps_its_adaptive_scale_mid_period(tmp_path):
    """The act3 reward's Δv scale adapts every 1500 env steps on the episodes finished since its last update: a
    run stopped at 1024 steps and resumed must go on counting from there (its checkpoint holds the scale's whole
    state), so at the end the scale has counted every step the run collected, as one uninterrupted run does."""
    run_dir = tmp_path / "run"
    small = ["+obs=none", "env=act3", "ppo=fast", "ppo.num_envs=8", "ppo.batch_size=512", "ppo.minibatch_size=512",
             "ppo.epochs=1", "train.total_steps=2048", "train.checkpoint_every=1", "train.eval_episodes=0", *QUIET]
    run_train(*small, "train.stop_after_iterations=2", f"hydra.run.dir={run_dir}")
    assert load_checkpoint(run_dir)["env_state"]["env_steps"] == 1024
    run_train(f"train.resume={run_dir}", *QUIET)
    final = load_checkpoint(run_dir)
    assert final["collected_steps"] == 2048 and final["env_state"]["env_steps"] == 2048


def test_the_act3_curriculum_is_trainer_state_that_a_checkpoint_resumes_mid_period(tmp_path):
    """The Δv curriculum of docs/observations_and_reward.md, by hand on 250 envs (6 steps a 1500-step period):
    period 1 ends 100 episodes at 95 points and 50 at 90 (mean fraction 93.3/99 >= 0.9: s 0.001 -> 0.00105);
    period 2 ends 30 at 99, then (after a checkpoint mid-period) 10 at 70 (91.75/99 >= 0.9: s -> 0.0011); period 3
    ends none (unchanged). A run resumed from the checkpoint gives the values of the uninterrupted one (losing the
    period's sums would give 70/99 <= 0.8, down; losing the step count, no update yet), and the env's reward
    reads the trainer's s."""
    from tensordict import TensorDict

    from inspection.trainer import OneDeputy, build, curriculum_step, restore, start, write_checkpoint

    from omegaconf import open_dict

    cfg = composed("+obs=none", "env=act3", "ppo.num_envs=250", "ppo.batch_size=500", "ppo.minibatch_size=250", *QUIET)
    with open_dict(cfg):
        del cfg["hydra"]  # the run's config without Hydra's node, as launch hands it over
    cfg = validate(cfg)
    recipe, run = OneDeputy(cfg, {}), start(cfg, tmp_path, {})
    events = {2: (100, 95), 5: (50, 90), 8: (30, 99), 11: (10, 70)}  # call -> (episodes ended, their points)

    def step(call: int):
        ended, points = events.get(call, (0, 0))
        done = torch.arange(250).unsqueeze(-1) < ended
        return TensorDict({"next": {"done": done, "num_inspected": torch.full((250, 1), points)}}, batch_size=[250])

    whole = build(recipe, torch.device("cpu"), 0)
    hook, expected = curriculum_step(whole.env, whole.curriculum), {6: 1.05e-3, 9: 1.05e-3, 12: 1.1e-3, 18: 1.1e-3}
    for call in range(1, 19):
        hook(step(call))
        if call in expected:
            assert whole.env.base_env.delta_v_scale.item() == pytest.approx(expected[call], rel=1e-6), call  # a float32 step
        if call == 9:
            write_checkpoint(whole, run, recipe, finished=False)
    resumed = build(recipe, torch.device("cpu"), 0)
    restore(resumed, load_checkpoint(tmp_path))
    hook = curriculum_step(resumed.env, resumed.curriculum)
    assert resumed.env.base_env.delta_v_scale.item() == pytest.approx(1.05e-3, rel=1e-6)  # before its first step
    for call in range(10, 19):
        hook(step(call))
    assert resumed.curriculum.state_dict().keys() == whole.curriculum.state_dict().keys()
    for key, value in whole.curriculum.state_dict().items():
        assert torch.equal(torch.as_tensor(resumed.curriculum.state_dict()[key]), torch.as_tensor(value)), key
    env = resumed.env.base_env  # one step at full thrust: 0.01 · (points seen) − s · Δv
    td = env.reset()
    td["action"] = torch.ones(250, 3)
    out = env.step(td)["next"]
    torch.testing.assert_close(out["reward"], 0.01 * out["num_inspected"].double() - 1.1e-3 * out["delta_v"] - 1.0 *
                               out["crash"].double() + out["success"].double(), rtol=0, atol=1e-8)


def wait_for(path: Path, seconds: float = 120) -> None:
    deadline = time.time() + seconds
    while not path.exists():
        assert time.time() < deadline, f"{path} did not appear within {seconds} s"
        time.sleep(0.2)


def test_a_live_run_cannot_be_resumed_and_a_killed_one_can(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    live = launch("inspection.train", "+obs=none", "seed=1", "train.total_steps=150000", "train.checkpoint_every=1",
                  "train.eval_episodes=0", f"hydra.run.dir={run_dir}", *QUIET, cwd=tmp_path)
    try:
        wait_for(run_dir / "checkpoints" / CHECKPOINT_NAME)
        code, output = run_command(f"train.resume={run_dir}", "train.total_steps=150000")
        assert code not in (0, None)
        assert f"run folder {str(run_dir)!r} is in use by another process (pid {live.pid})" in output
        assert live.poll() is None  # it goes on
    finally:
        live.kill()
        live.communicate()
    # what a kill -9 mid-write leaves: a temporary beside last.pt, named after the dead writer
    orphan = run_dir / "checkpoints" / f".{CHECKPOINT_NAME}.{live.pid}.tmp"
    orphan.write_bytes(b"half a checkpoint")
    collected = load_checkpoint(run_dir)["collected_steps"]
    resumed = run_train(f"train.resume={run_dir}", f"train.total_steps={collected + 1500}", *QUIET)
    assert f"done: {collected + 1500} steps" in resumed.stdout
    assert not orphan.exists() and f"removed {orphan}" in resumed.stdout


@pytest.mark.slow
def test_resume_after_a_kill(tmp_path):
    run_dir = tmp_path / "run"
    args = ["+obs=none", "seed=4", "train.total_steps=15000", "train.checkpoint_every=2", "train.eval_episodes=2",
            f"hydra.run.dir={run_dir}", *QUIET]
    process = subprocess.Popen([sys.executable, "-m", "inspection.train", *args], cwd=REPO,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not (run_dir / "checkpoints" / CHECKPOINT_NAME).exists() and time.time() < deadline:
            time.sleep(0.2)
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait()
    before = load_checkpoint(run_dir)
    assert not before["finished"] and before["collected_steps"] < 15000
    run_train(f"train.resume={run_dir}", *QUIET)
    after = load_checkpoint(run_dir)
    assert after["finished"] and after["collected_steps"] == 15000


# ------------------------------------------------------------------ sweeps
def check_sweep(sweep: Path) -> None:
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))  # .submitit
    # <job number>_<overrides>, in launch order: +obs=none,all seed=0,1
    assert jobs == [f"{i}_obs-{obs}_seed-{seed}"
                    for i, (obs, seed) in enumerate((obs, seed) for obs in ("none", "all") for seed in (0, 1))]
    for job in jobs:
        checkpoint = load_checkpoint(sweep / job)
        assert checkpoint["finished"] and checkpoint["collected_steps"] == 3000
        assert job.endswith(f"_obs-{checkpoint['obs']}_seed-{checkpoint['config']['seed']}")
        assert checkpoint["config"]["num_threads"] == 1
        assert scalars(sweep / job).Scalars("episode/reward")


def test_sweep_basic_launcher_runs_four_jobs(tmp_path):
    sweep = tmp_path / "multirun"
    run_train("-m", "+obs=none,all", "seed=0,1", "train.total_steps=3000", "train.eval_episodes=0",
              f"hydra.sweep.dir={sweep}", *QUIET)
    check_sweep(sweep)


@pytest.mark.slow
def test_sweep_joblib_launcher_two_workers_one_thread(tmp_path):
    sweep = tmp_path / "multirun"
    result = run_train("-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "+obs=none,all", "seed=0,1",
                       "train.total_steps=3000", "train.eval_episodes=0", f"hydra.sweep.dir={sweep}", *QUIET)
    assert "Joblib" in result.stdout + result.stderr
    assert "threads=1" in result.stdout
    check_sweep(sweep)


@pytest.mark.slow
def test_sweep_submitit_local(tmp_path):
    sweep = tmp_path / "multirun"
    run_train("-m", "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10", "+obs=none,all", "seed=0,1",
              "train.total_steps=3000", "train.eval_episodes=0", f"hydra.sweep.dir={sweep}", *QUIET, timeout=600)
    check_sweep(sweep)


# --------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "args, message",
    [
        ([], "add +obs=all (all sensors, 11 inputs) or +obs=none"),
        (["+obs=foo"], "Could not find 'obs/foo'"),
        (["+obs=all", "seed=-1"], "seed must be >= 0 and < 2**31, got -1"),
        (["+obs=all", "ppo.minibatch_size=1000"], "ppo.batch_size (1500) must be a multiple of ppo.minibatch_size (1000)"),
        (["+obs=all", "ppo.lerning_rate=1"], "Key 'lerning_rate' not in 'PPOSchema'"),
        (["+obs=all", "ppo.value_clip_style=foo"], "Invalid value 'foo', expected one of [rllib, ppo2]"),
        (["+obs=all", "ppo.lr=-1"], "ppo.lr must be > 0 and <= 1, got -1.0"),
    ],
)
def test_bad_input_fails_before_training(tmp_path, monkeypatch, capsys, args, message):
    """Through the command line: a bad setting stops before any work and leaves no folder."""
    run_dir = tmp_path / "run"
    code, output = run_command(*args, f"hydra.run.dir={run_dir}", *QUIET)
    assert code not in (0, None)
    assert message in output
    assert not run_dir.exists()  # a failed start leaves no folder behind


def test_missing_obs_fails_from_the_command_line(tmp_path):
    result = run_train(check=False, cwd=tmp_path)  # the default folder: created by Hydra, removed on the failure
    assert result.returncode != 0 and "add +obs=all (all sensors, 11 inputs) or +obs=none" in result.stderr
    assert list(tmp_path.rglob("*")) == []  # not even an empty outputs/train/<date>


def composed(*overrides: str):
    from inspection import schema

    schema.register()  # the typed schemas train.yaml names (inspection.train registers them at its import)
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=list(overrides), return_hydra_config=True)


def test_the_schema_types_the_config_before_anything_runs(tmp_path):
    """A value of the wrong type stops the composition (inspection/schema.py): Hydra names the key, the value
    and the type, and no run folder is made."""
    result = run_train("+obs=none", "ppo.batch_size=2.5", f"hydra.run.dir={tmp_path / 'run'}", check=False, cwd=tmp_path)
    assert result.returncode != 0
    assert "Value '2.5' of type 'float' could not be converted to Integer" in result.stderr
    assert "full_key: ppo.batch_size" in result.stderr
    result = run_train("+obs=none", "train.eval_episodes=many", f"hydra.run.dir={tmp_path / 'run'}", check=False,
                       cwd=tmp_path)
    assert "full_key: train.eval_episodes" in result.stderr and not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "override, message",
    [
        ("ppo.num_envs=7", "must be a multiple of ppo.num_envs (7)"),
        ("ppo.lr=0", "ppo.lr must be > 0 and <= 1, got 0"),
        ("progress=sometimes", "progress must be one of [auto, true, false], got 'sometimes'"),
        ("train.total_steps=0", "train.total_steps must be >= 1 and <= 1e12, got 0"),
        ("train.total_steps=1000.5", "train.total_steps must be a whole number of steps, got 1000.5"),
        ("ppo.total_steps=1.5", "ppo.total_steps must be a whole number of steps, got 1.5"),
        ("train.total_steps=1000000000001", "train.total_steps must be >= 1 and <= 1e12, got 1000000000001"),
        ("env.max_distance=8", "env.max_distance (8.0) must be > env.crash_radius (10.0)"),
        ("rta.discrete_dt=0", "rta.discrete_dt must be > 0 and <= 6118, got 0.0"),
        ("env.dt=1e300", "env.dt must be > 0 and <= 6118"),
        ("rta.discrete_dt=1e300", "rta.discrete_dt must be > 0 and <= 6118"),
        ("rta.discrete_iters=1000000000", "rta.discrete_iters must be >= 1 and <= 100, got 1000000000"),
        ("ppo.lr=1e300", "ppo.lr must be > 0 and <= 1, got 1e+300"),
        ("ppo.lr=nan", "ppo.lr must be a finite number, got nan"),
        ("ppo.init_log_std=1e300", "ppo.init_log_std must be >= -20 and <= 5, got 1e+300"),
        ("ppo.kl_coeff=1e300", "ppo.kl_coeff must be >= 0 and <= 1e+06, got 1e+300"),
        ("ppo.num_envs=100000000", "ppo.num_envs must be >= 1 and <= 1048576, got 100000000"),
        ("device=tpu", "device must be auto, cpu, cuda or cuda:N"),
        ("num_threads=0", "num_threads must be >= 1, got 0"),
    ],
)
def test_validate_names_the_offending_value(override, message):
    cfg = composed("+obs=none", override)
    with pytest.raises(ConfigError) as error:
        validate(cfg)
    assert message in str(error.value)


def test_a_budget_typed_as_a_float_with_an_integral_value_is_an_int():
    cfg = validate(composed("+obs=none", "ppo.total_steps=2e6"))  # train.total_steps follows ppo's
    assert (cfg.ppo.total_steps, cfg.train.total_steps) == (2_000_000, 2_000_000)
    assert type(cfg.ppo.total_steps) is int and type(cfg.train.total_steps) is int
    assert validate(composed("+obs=none", "train.total_steps=1e12")).train.total_steps == 10**12  # the bound itself


def test_presets_and_output_folders():
    cfg = validate(composed("+obs=all"))
    assert cfg.ppo.total_steps == cfg.train.total_steps == 5_000_000
    assert (cfg.ppo.batch_size, cfg.ppo.minibatch_size, cfg.ppo.epochs, cfg.ppo.lr) == (1500, 1500, 30, 5e-5)
    assert (cfg.ppo.gamma, cfg.ppo.gae_lambda, cfg.ppo.clip_epsilon, cfg.ppo.kl_coeff, cfg.ppo.kl_target) == (
        0.99, 0.928544, 0.3, 0.2, 0.01)
    assert cfg.hydra.run.dir.startswith("outputs/train/")
    assert cfg.hydra.sweep.dir.startswith("outputs/multirun/")
    assert cfg.hydra.job.override_dirname == "+obs-all"  # the folder name makes it obs-all
    fast = composed("+obs=all", "ppo=fast")
    validate(fast)
    assert fast.ppo.num_envs > cfg.ppo.num_envs and fast.ppo.epochs < cfg.ppo.epochs
    act3 = composed("+obs=none", "env=act3")
    assert (act3.env.reward, act3.env.crash_radius, act3.env.max_distance) == ("act3", 15.0, 800.0)
    on = composed("+obs=none", "rta=on")
    validate(on)
    assert on.rta.enabled is True


def test_kl_coefficient_follows_rllib():
    assert update_kl_coeff(0.2, 0.03, 0.01) == pytest.approx(0.3)
    assert update_kl_coeff(0.2, 0.004, 0.01) == pytest.approx(0.1)
    assert update_kl_coeff(0.2, 0.01, 0.01) == 0.2


def test_training_with_the_filter_in_the_loop(tmp_path):
    run_dir = tmp_path / "run"
    result = run_train("+obs=none", "rta=on", "train.total_steps=1500", "train.eval_episodes=2",
                       f"hydra.run.dir={run_dir}", *QUIET)
    assert "rta=on" in result.stdout and "done: 1500 steps" in result.stdout
    policy = load_policy(run_dir)
    assert policy.composition.enabled("rta") and policy.composition.transforms["rta"]["solver"] == "exact"
    assert "rta_intervened" in policy.composition.build(2, seed=0).reset().keys()
    off = policy.composition.replace(rta=None)
    assert "rta_intervened" not in off.build(2, seed=0).reset().keys()


def test_make_env_with_and_without_the_filter():
    env = make_env("none", 4, seed=0)
    td = env.reset()
    assert td["observation"].shape == (4, 6) and td["observation"].dtype == torch.float32
    assert "is_init" in td.keys()
    spec = {"_target_": "inspection.rta.transform.SafetyFilter"}
    filtered = make_env("none", 2, transforms=[spec], seed=0)
    td = filtered.rand_step(filtered.reset())
    assert "rta_intervened" in td["next"].keys()
    assert len(make_env("none", 2, transforms=[{**spec, "enabled": False}]).transform) == len(env.transform)


# ---------------------------------------------------------- resume=auto
@pytest.mark.slow
def test_resume_auto_in_fixed_sweep_folders_goes_on_skips_finished_and_refuses_another_config(tmp_path):
    """inspection.reproduce's training: a relaunch of the same sweep resumes killed jobs from their checkpoint,
    skips finished ones, and refuses a folder whose run has another config."""
    sweep = tmp_path / "sweep"
    common = ["-m", "+obs=none", "seed=0,1", "train.total_steps=3000", "train.eval_episodes=0", "train.resume=auto",
              f"hydra.sweep.dir={sweep}", "hydra.sweep.subdir=obs-${obs.variant}_seed-${seed}", *QUIET]
    first = run_train(*common, "train.checkpoint_every=1", "train.stop_after_iterations=1")
    assert first.stdout.count("stopped after iteration 1") + first.stderr.count("stopped after iteration 1") == 2
    for seed in (0, 1):
        assert load_checkpoint(sweep / f"obs-none_seed-{seed}")["collected_steps"] == 1500
    second = run_train(*common)
    text = second.stdout + second.stderr
    assert text.count("resuming") == 2 and text.count("done: 3000 steps, 2 iterations; 1500 steps") == 2
    third = run_train(*common)
    text = third.stdout + third.stderr
    assert text.count("is finished (3000 steps): skipped") == 2 and "done:" not in text
    refused = run_train(*common, "ppo.lr=0.1", check=False)
    assert refused.returncode != 0
    assert "ppo.lr: 5e-05 in the checkpoint, 0.1 now" in refused.stderr
    assert load_checkpoint(sweep / "obs-none_seed-0")["config"]["ppo"]["lr"] == 5e-05  # untouched


def test_the_curves_of_chosen_runs_come_as_a_figure_and_bad_runs_are_refused(trained_run, tmp_path, capsys):
    from inspection.report import curves_main

    run_dir, _, _ = trained_run
    out = curves_main(["--run", f"paper preset={run_dir}", "--out", str(tmp_path / "curves")])
    assert out.with_suffix(".png").is_file() and out.with_suffix(".png").stat().st_size > 10_000
    (tmp_path / "empty").mkdir()
    for bad, message in ((["--run", "x"], "LABEL=FOLDER"), (["--run", f"x={tmp_path / 'none'}"], "not a folder"),
                         (["--run", f"x={tmp_path / 'empty'}"], "no trained NNC")):
        with pytest.raises(SystemExit) as stop:
            curves_main([*bad, "--out", str(tmp_path / "y")])
        assert stop.value.code == 2 and message in capsys.readouterr().err, bad
    assert not (tmp_path / "y.png").exists()


# ------------------------------------------------------- stops and refused writes
TINY = ["+obs=none", "ppo=fast", "ppo.num_envs=8", "ppo.batch_size=1024", "ppo.minibatch_size=1024", "ppo.epochs=1",
        "train.eval_episodes=0", *QUIET]  # iterations of 1024 steps, a fraction of a second each


def start_train(*args: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    env.pop("INSPECTION_TRACEBACK", None)
    return subprocess.Popen([sys.executable, "-m", "inspection.train", *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_line(path: Path, text: str, count: int = 1, seconds: float = 180) -> None:
    deadline = time.time() + seconds
    while not (path.is_file() and path.read_text().count(text) >= count):
        assert time.time() < deadline, f"{text!r} did not appear {count} time(s) in {path} within {seconds} s"
        time.sleep(0.1)


def signalled(process: subprocess.Popen, log: Path, number: int, launches: int = 1) -> tuple[str, str]:
    """Send ``number`` once the run logged the line before its first iteration (``launches``: the how-manieth launch
    into that log), then wait for its end."""
    try:
        wait_for_line(log, "iterations of", launches)
        process.send_signal(number)
        return process.communicate(timeout=180)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


STOP_LINE = re.compile(r"stopped by (SIG\w+) after iteration (\d+) \((\d+) of (\d+) steps\), checkpoint written: "
                       r"go on with: (python -m inspection\.train .*)")


def test_ctrl_c_writes_a_checkpoint_and_ends_with_one_line_that_says_how_to_go_on(tmp_path):
    """SIGINT mid-run (a budget typed as a person types it, 1e6): a checkpoint at the end of the iteration, one line
    on stderr with the command that goes on, exit status 75; the pasted command finishes the run, each step once."""
    process = start_train(*TINY, "train.total_steps=1e6", "train.checkpoint_every=1000", "hydra.run.dir=run", cwd=tmp_path)
    out, err = signalled(process, tmp_path / "run" / "train.log", signal.SIGINT)
    assert process.returncode == STOPPED_STATUS, err
    assert "Traceback" not in out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    name, iteration, collected, total, command = STOP_LINE.fullmatch(lines[0]).groups()
    assert (name, int(total)) == ("SIGINT", 977 * 1024)  # 1e6 steps in whole batches of 1024
    assert int(collected) == int(iteration) * 1024 and command == "python -m inspection.train train.resume=run"
    checkpoint = load_checkpoint(tmp_path / "run")  # written by the stop: the periodic ones come every 1000 iterations
    assert (checkpoint["collected_steps"], checkpoint["iteration"], checkpoint["finished"]) == (int(collected), int(iteration), False)
    assert lines[0] in (tmp_path / "run" / "train.log").read_text()

    budget = int(collected) + 1024
    resumed = run_printed(command, tmp_path, f"train.total_steps={budget}", *QUIET)
    assert f"done: {budget} steps, {int(iteration) + 1} iterations" in resumed.stdout
    assert [e.step for e in scalars(tmp_path / "run").Scalars("loss/total")] == list(range(1024, budget + 1, 1024))


def test_sigterm_and_sigusr1_stop_a_resume_auto_run_that_goes_on_with_its_own_command(tmp_path):
    """What a scheduler sends (SIGTERM; SIGUSR1 before a time limit) stops as Ctrl-C does. A job launched with
    train.resume=auto goes on with its own command line, from its checkpoint."""
    args = [*TINY, "train.total_steps=1e6", "train.checkpoint_every=1000", "train.resume=auto", "hydra.run.dir=run"]
    log = tmp_path / "run" / "train.log"
    out, err = signalled(start_train(*args, cwd=tmp_path), log, signal.SIGTERM)
    name, iteration, collected, _, command = STOP_LINE.fullmatch(err.strip()).groups()
    assert name == "SIGTERM" and command == "python -m inspection.train " + " ".join(args)
    process = start_train(*args, cwd=tmp_path)  # the printed command, again
    out, err = signalled(process, log, signal.SIGUSR1, launches=2)
    assert process.returncode == STOPPED_STATUS, err
    assert f"resuming run at iteration {iteration}, {collected} of" in out
    name, later, more, _, again = STOP_LINE.fullmatch(err.strip()).groups()
    assert name == "SIGUSR1" and again == command and int(later) > int(iteration)
    assert load_checkpoint(tmp_path / "run")["collected_steps"] == int(more) == int(later) * 1024


def test_a_stop_while_the_run_is_set_up_leaves_no_folder_and_says_to_start_again(tmp_path):
    """The lock file appears once the stop handlers are in place, before the env is built: a SIGINT then stops the
    run before it writes anything of its own."""
    args = [*TINY, "train.total_steps=1e6", "hydra.run.dir=outputs/run"]
    process = start_train(*args, cwd=tmp_path)
    try:
        deadline = time.time() + 180
        while not (tmp_path / "outputs" / "run" / ".lock").exists():
            assert time.time() < deadline and process.poll() is None, process.communicate()
            time.sleep(0.01)
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=180)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == STOPPED_STATUS, err
    assert err.strip().splitlines() == ["stopped by SIGINT before training began, nothing new written: start again with: "
                                        f"python -m inspection.train {' '.join(args)}"]
    assert list(tmp_path.iterdir()) == []  # not even outputs/


def test_a_fresh_start_in_the_folder_of_one_killed_before_its_first_checkpoint_shows_each_step_once(tmp_path):
    """A run stopped before its first checkpoint (train.stop_after_iterations stops as if killed) and relaunched
    with train.resume=auto starts afresh in its folder: TensorBoard must show each step once, one hparams row."""
    args = [*TINY, "train.total_steps=3072", "train.checkpoint_every=100", "train.resume=auto", "hydra.run.dir=run"]
    run_train(*args, "train.stop_after_iterations=2", cwd=tmp_path)
    assert not (tmp_path / "run" / "checkpoints" / CHECKPOINT_NAME).exists()
    again = run_train(*args, cwd=tmp_path)
    assert "done: 3072 steps, 3 iterations" in again.stdout
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    assert [e.step for e in scalars(tmp_path / "run").Scalars("loss/total")] == [1024, 2048, 3072]
    rows = [value for path in (tmp_path / "run").glob("events.out.tfevents.*") for event in EventFileLoader(str(path)).Load()
            for value in event.summary.value if value.tag == "_hparams_/session_start_info"]
    assert len(rows) == 1  # one hparams row
    # a new start (no train.resume) in a folder that now holds a run is refused, and leaves the run's record as it was
    record = (tmp_path / "run" / ".hydra" / "overrides.yaml").read_text()
    refused = run_train(*TINY, "train.total_steps=1024", "hydra.run.dir=run", check=False, cwd=tmp_path)
    assert refused.returncode == 2 and refused.stderr.strip().splitlines() == [
        "error: 'run' holds a run (checkpoints/last.pt): go on with it with train.resume=run, or give this run another "
        "folder"], refused.stderr
    assert (tmp_path / "run" / ".hydra" / "overrides.yaml").read_text() == record
    assert load_checkpoint(tmp_path / "run")["collected_steps"] == 3072


def test_a_start_that_fails_building_the_env_leaves_nothing(tmp_path):
    result = run_train(*TINY, "+transforms.mine={_target_: inspection.env.NoSuchTransform}", "hydra.run.dir=run",
                       check=False, cwd=tmp_path)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "inspection.env.NoSuchTransform" in result.stderr
    assert list(tmp_path.iterdir()) == []


def one_line(result: subprocess.CompletedProcess) -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stdout, result.stdout[-2000:] + result.stderr[-3000:]
    return lines[0]


def test_a_file_where_the_checkpoints_folder_should_be_is_one_line_before_any_work(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoints").write_text("in the way")
    result = run_train(*TINY, "train.total_steps=2048", "hydra.run.dir=run", check=False, cwd=tmp_path)
    assert result.returncode == WRITE_FAILED_STATUS
    assert one_line(result) == "error: cannot write 'run/checkpoints': File exists (a file where a folder is needed)"
    assert not list((tmp_path / "run").glob("events.out.tfevents.*"))  # before any work


def test_an_output_folder_that_cannot_be_written_is_one_line(tmp_path):
    """A read-only file system (root: permissions do not bite), else a folder without write permission."""
    closed = tmp_path / "closed"
    closed.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(closed)], capture_output=True)
    if mounted.returncode:
        closed.chmod(0o555)
    try:
        result = run_train(*TINY, "train.total_steps=2048", f"hydra.run.dir={closed / 'run'}", check=False)
        assert result.returncode == WRITE_FAILED_STATUS
        cause = "Read-only file system" if mounted.returncode == 0 else "Permission denied"
        assert one_line(result) == f"error: cannot write {str(closed / 'run')!r}: {cause}"
    finally:
        if mounted.returncode == 0:
            subprocess.run(["umount", "-l", str(closed)], check=True)
        closed.chmod(0o755)


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MiB file system (tmpfs; mounting needs root): a checkpoint of ``TINY`` (1.7 MB) fits, its next atomic
    write (a second copy beside it) does not."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(disk)], capture_output=True)
    if mounted.returncode:
        pytest.skip(f"cannot mount a small file system here: {mounted.stderr.decode().strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=True)


def test_a_full_disk_is_one_line_keeps_the_last_checkpoint_and_the_run_goes_on_once_there_is_space(tmp_path, small_disk):
    result = run_train(*TINY, "train.total_steps=4096", "train.checkpoint_every=1", "hydra.run.dir=disk/run",
                       check=False, cwd=tmp_path)
    assert result.returncode == WRITE_FAILED_STATUS
    line = one_line(result)
    assert line.startswith("error: cannot write 'disk/run/checkpoints/last.pt': No space left on device; its last "
                           "checkpoint is intact; go on once it can be written with: "), line
    assert load_checkpoint(tmp_path / "disk" / "run")["collected_steps"] == 1024  # the first; the second did not fit
    assert sorted(p.name for p in (small_disk / "run" / "checkpoints").iterdir()) == [CHECKPOINT_NAME]  # no temporary
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_disk)], check=True)  # space again
    resumed = run_printed(line.split(" with: ", 1)[1], tmp_path, *QUIET)
    assert "done: 4096 steps, 4 iterations" in resumed.stdout
