"""PPO-Lagrangian (``learn=lagrangian``, docs/training.md#the-lagrangian-way): the multiplier against Adam worked by
hand, the episodes' costs of a batch by hand, the surrogate's weighing of the cost advantage, the config's refusals
and a real 1-iteration training that logs λ and the cost to TensorBoard and resumes them."""

import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from inspection import CONFIG_DIR, schema
from inspection.lagrangian import Multiplier, ended_episode_costs
from inspection.ppo import ppo_loss

LR, INIT = 0.035, 0.001  # OmniSafe's PPOLag: lambda_lr, lagrangian_multiplier_init


def adam_by_hand(costs, limit, lr=LR, init=INIT):
    """λ after each update: Adam (β 0.9, 0.999, ε 1e-8) on g = −(J − limit), then max(0, ·)."""
    value, m, v, out = init, 0.0, 0.0, []
    for t, cost in enumerate(costs, 1):
        g = -(cost - limit)
        m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
        value = max(0.0, value - lr * (m / (1 - 0.9**t)) / (math.sqrt(v / (1 - 0.999**t)) + 1e-8))
        out.append(value)
    return out


def test_the_multiplier_rises_over_the_limit_and_falls_to_zero_under_it():
    costs = [5.0, 5.0, 5.0] + [0.0] * 30  # J_c above the limit 1 three times, then below
    multiplier = Multiplier(cost_limit=1.0, lr=LR, init=INIT)
    values = [multiplier.update(cost) for cost in costs]
    # Adam's first steps are lr each: 0.001 + 0.035, + 0.035 (by hand)
    assert values[0] == pytest.approx(0.036, abs=1e-9) and values[1] == pytest.approx(0.071, abs=1e-9)
    assert values == pytest.approx(adam_by_hand(costs, 1.0), abs=1e-12)
    assert values[2] > values[1] and min(values) == 0.0 and values[-1] == 0.0  # down to 0, never below
    falling = Multiplier(cost_limit=1.0, lr=LR, init=0.5)
    assert falling.update(0.2) == pytest.approx(0.5 - LR, abs=1e-9)  # under the limit: down at once


def test_the_multiplier_resumes_from_its_state():
    first, costs = Multiplier(1.0, LR, INIT), [4.0, 3.0, 0.5, 0.0]
    first.update(costs[0])
    first.update(costs[1])
    second = Multiplier(1.0, LR, 0.7)
    second.load_state_dict(first.state_dict())
    assert [second.update(c) for c in costs[2:]] == pytest.approx(adam_by_hand(costs, 1.0)[2:], abs=1e-12)


def test_the_episodes_costs_of_a_batch_by_hand():
    cost = torch.tensor([[1.0, 2.0, 3.0, 4.0], [0.0, 1.0, 0.0, 1.0], [0.5, 0.5, 0.5, 0.5]], dtype=torch.float64)
    done = torch.tensor([[0, 1, 0, 0], [1, 0, 0, 1], [0, 0, 0, 0]], dtype=torch.bool)
    running = torch.tensor([10.0, 5.0, 1.0], dtype=torch.float64)  # their episodes' cost before the batch
    ended, left = ended_episode_costs(cost, done, running)
    assert ended.tolist() == [10 + 1 + 2, 5 + 0, 1 + 0 + 1]  # env 0's, then env 1's two
    assert left.tolist() == [3 + 4, 0.0, 1 + 2.0]


@pytest.mark.parametrize("team", [(), (3,)])  # one deputy's minibatch [n, ...], a team's [n, M, ...]
def test_the_surrogate_weighs_the_cost_advantage_as_omnisafe(team):
    torch.manual_seed(0)
    actor, critic, cost_critic = (torch.nn.Linear(4, 6), torch.nn.Linear(4, 1), torch.nn.Linear(4, 1))
    n, exclude = (32, *team), (-2,) if team else ()
    batch = {"observation": torch.randn(*n, 4), "action": torch.randn(*n, 3), "action_log_prob": torch.randn(*n),
             "advantage": torch.randn(*n, 1), "value_target": torch.randn(*n, 1), "state_value": torch.randn(*n, 1),
             "loc": torch.randn(*n, 3), "scale": torch.rand(*n, 3) + 0.5,
             "cost_advantage": torch.randn(*n, 1) * 3 + (torch.arange(3.0).reshape(3, 1) if team else 0.0),
             "cost_value_target": torch.randn(*n, 1)}
    ppo = SimpleNamespace(normalize_advantage=True, clip_epsilon=0.2, value_clip_style="rllib", value_clip=None,
                          critic_coeff=0.5, entropy_coeff=0.0)
    lam = 0.4
    _, stats = ppo_loss(actor, critic, batch, ppo, 0.2, exclude, cost=(cost_critic, lam))
    a_r = batch["advantage"]  # standardized (Bessel), A_c centred: OmniSafe's buffer; a team's per deputy
    a_r = (a_r - a_r.mean(0)) / a_r.std(0)
    a_c = batch["cost_advantage"] - batch["cost_advantage"].mean(0)
    plain = dict(batch, advantage=(a_r - lam * a_c) / (1 + lam))
    _, expected = ppo_loss(actor, critic, plain, SimpleNamespace(**{**vars(ppo), "normalize_advantage": False}), 0.2)
    torch.testing.assert_close(stats["objective"], expected["objective"])
    error = ((cost_critic(batch["observation"]) - batch["cost_value_target"]) ** 2).mean()
    torch.testing.assert_close(stats["cost_critic"], 0.5 * error)
    torch.testing.assert_close(stats["total"], expected["total"] + 0.5 * error)


@pytest.mark.parametrize("extra, given", [(["rta=on"], "rta=on"), (["train.population=2"], "train.population > 1")])
def test_the_lagrangian_way_refuses_the_filter_and_populations(extra, given):
    schema.register()
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["+obs=none", "learn=lagrangian", *extra])
    with pytest.raises(schema.ConfigError) as error:
        schema.checked(cfg, schema.TrainConfig)
    assert str(error.value).endswith(f"learn=lagrangian trains one run without the filter (rta=off, "
                                     f"train.population=1), got {given}")


# ------------------------------------------------------------- through the entry point
TINY = ["+obs=none", "learn=lagrangian", "ppo=fast", "ppo.num_envs=8", "ppo.batch_size=512", "ppo.minibatch_size=256",
        "ppo.epochs=1", "env.max_steps=40", "train.total_steps=1024", "train.checkpoint_every=1",
        "train.eval_episodes=0", "progress=false", "num_threads=1"]


def train(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}  # PYTHONPATH inherited
    result = subprocess.run([sys.executable, "-m", "inspection.train", *args], cwd=cwd, env=env, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


@pytest.mark.integration
@pytest.mark.parametrize("team", [[], ["team=2"]])
def test_a_lagrangian_run_logs_the_multiplier_and_the_cost_and_resumes_them(tmp_path, team):
    run_dir = tmp_path / "run"
    train(*TINY, *team, "train.stop_after_iterations=1", f"hydra.run.dir={run_dir}", cwd=tmp_path)
    first = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)["lagrangian"]
    train(f"train.resume={run_dir}", "progress=false", "num_threads=1", cwd=tmp_path)
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    series = {tag: [(s.step, s.value) for s in events.Scalars(tag)] for tag in
              ("lagrangian/multiplier", "lagrangian/episode_cost", "lagrangian/step_cost", "loss/cost_critic")}
    assert {tag: [step for step, _ in values] for tag, values in series.items()} == {tag: [512, 1024] for tag in series}
    costs = [value for _, value in series["lagrangian/episode_cost"]]  # 40-step episodes: some end in each batch
    assert all(value > 0 for _, value in series["lagrangian/step_cost"])  # an untrained policy unfiltered breaks rows
    # the resumed λ is Adam's second step from the first's state (a fresh Adam would step lr again: 0.071)
    assert [value for _, value in series["lagrangian/multiplier"]] == pytest.approx(adam_by_hand(costs, 1.0), rel=1e-6)
    assert first["multiplier"].item() == pytest.approx(adam_by_hand(costs[:1], 1.0)[0], rel=1e-9)
    final = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    assert final["lagrangian"]["optimizer"]["state"][0]["step"].item() == 2
    assert {k: final["config"]["learn"][k] for k in ("way", "cost_limit", "multiplier_lr", "multiplier_init")} == \
        {"way": "lagrangian", "cost_limit": 1.0, "multiplier_lr": LR, "multiplier_init": INIT}
    assert final["lagrangian"]["cost_value"].keys() == final["value"].keys()  # the critic's layout, trained apart
    assert not any(torch.equal(final["lagrangian"]["cost_value"][k], first["cost_value"][k]) for k in final["value"]
                   if k.endswith("weight"))
