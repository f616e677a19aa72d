"""SafetyFilter: the RTA as a torchrl action transform on InspectionEnv."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from inspection.controllers import ControllerPolicy, LQRPolicy, toward_chief_control
from inspection.dynamics import ORBIT_PERIOD
from inspection.env import InspectionEnv
from inspection.rta import InspectionRTA, SafetyFilter
from inspection.rta.transform import RECORD_KEYS

F64 = torch.float64
EXP_STATE = {"position": [21.8, -11.3, 41.8], "velocity": [0.0, 0.0, 0.0], "sun_angle": [3.42]}


def reset_to(env, state: TensorDict) -> TensorDict:
    """Reset ``env`` to a given state. TransformedEnv.reset keeps only reset and state-spec keys of its input,
    and the base env declares position/velocity/sun_angle as observations, so the given state would be lost:
    reset the base env, then let the transforms add their keys."""
    if isinstance(env, TransformedEnv):
        return env.transform._reset(state, env.base_env.reset(state))
    return env.reset(state)


def experiment_start(env) -> TensorDict:
    B = env.batch_size[0]
    td = TensorDict({k: torch.tensor([v] * B, dtype=F64) for k, v in EXP_STATE.items()}, batch_size=[B])
    return reset_to(env, td)


def test_check_env_specs():
    env = TransformedEnv(InspectionEnv(batch_size=[3], obs="all", dt=10.0, seed=0), SafetyFilter())
    check_env_specs(env, seed=0)
    env = TransformedEnv(InspectionEnv(batch_size=[2], obs="none", dt=10.0, seed=0), SafetyFilter(discrete_dt=10.0))
    check_env_specs(env, seed=0)


def test_records_each_step_and_keeps_raw_action():
    env = TransformedEnv(InspectionEnv(batch_size=[2], obs="none", illumination=False, dt=1.0, seed=0), SafetyFilter())
    td0 = reset_to(env, TensorDict({"position": torch.tensor([[10.5, 0, 0], [60.0, 0, 0]], dtype=F64),
                                "velocity": torch.tensor([[-0.2, 0, 0], [0.0, 0, 0]], dtype=F64),
                                "sun_angle": torch.zeros(2, 1, dtype=F64)}, batch_size=[2]))
    for key in RECORD_KEYS:
        assert key in td0.keys()
    assert not td0["rta_intervened"].any()
    # a gentle push toward the chief: fine at 60 m at rest, cut at 10.5 m closing at 0.2 m/s
    policy = ControllerPolicy(lambda state: 0.1 * toward_chief_control(state))
    td = env.rollout(3, policy, auto_reset=False, tensordict=td0)
    nxt = td["next"]
    # the rollout keeps the policy's action; the base env got the filtered one
    assert torch.equal(td["action"].to(F64), nxt["action_desired"])
    assert nxt["rta_intervened"][0].all() and not nxt["rta_intervened"][1].any()
    assert not nxt["rta_infeasible"].any()
    assert (nxt["action_applied"][0, :, 0] > 0).all()  # near the boundary the filter brakes instead
    # the record equals a direct call of the filter on the state the step started from
    s = torch.cat([td["position"][:, 0], td["velocity"][:, 0]], -1)
    direct = InspectionRTA()(s, td["action"][:, 0].to(F64))
    assert torch.allclose(nxt["action_applied"][:, 0], direct["action"], atol=1e-12)
    assert torch.allclose(nxt["h"][:, 0], direct["h"])
    # the env moved with the applied action: its delta-v is that of the applied thrust
    assert torch.allclose(nxt["delta_v"][:, 0, 0], nxt["action_applied"][:, 0].to(torch.float32).to(F64).abs().sum(-1) / 12.0)


def test_an_env_past_its_episodes_end_gets_zero_thrust_and_the_others_their_filter():
    """Sub-envs that the step's input marks past_end (inspection.rollout's mark): zero thrust reaches the env (its Δv
    0), no flags, h NaN (not computed); the others exactly the filter's answer on the whole batch (it reads each state
    alone). ``done`` alone (the lab flies on after an episode's end) is filtered as any step."""
    env = TransformedEnv(InspectionEnv(batch_size=[6], obs="none", dt=10.0, seed=0), SafetyFilter())
    td = env.reset()
    p = td["position"]
    td["action"] = (-p / p.norm(dim=-1, keepdim=True)).to(torch.float32)  # 1 N toward the chief
    done = torch.tensor([[False], [True], [False], [False], [True], [False]])
    td["past_end"] = done
    state = torch.cat([td["position"], td["velocity"]], -1)
    expected = InspectionRTA()(state, td["action"].to(F64))
    nxt = env.step(td.clone())["next"]
    run, end = ~done[:, 0], done[:, 0]
    assert torch.equal(nxt["action_applied"][run], expected["action"][run])
    assert torch.equal(nxt["h"][run], expected["h"][run]) and nxt["h"][end].isnan().all()
    assert torch.equal(nxt["rta_intervened"][run, 0], expected["intervened"][run])
    assert torch.equal(nxt["action_applied"][end], torch.zeros(2, 3, dtype=F64))
    assert not nxt["rta_intervened"][end].any() and not nxt["rta_infeasible"].any()
    assert torch.equal(nxt["delta_v"][end], torch.zeros(2, 1, dtype=nxt["delta_v"].dtype))
    assert (nxt["delta_v"][run] > 0).all()
    td = td.exclude("past_end").set("done", done)
    assert torch.equal(env.step(td)["next", "action_applied"], expected["action"])
    for bad in (done.float(), done.expand(6, 2)):  # not bool, one mark per env
        with pytest.raises(ValueError, match="'past_end' marks each of the 6 sub-envs"):
            env.step(td.clone().set("past_end", bad))


def test_an_evaluation_marks_the_ended_episodes_and_its_numbers_stay_the_filters(monkeypatch):
    """run_episodes on three envs, one crashing at its first step (it starts at 2 m): every later
    step's QP has the two others only, and each episode's numbers are those of the same rollout filtering all three."""
    from inspection.rollout import run_episodes
    from inspection.rta import transform

    def episodes(mark: bool):
        env = TransformedEnv(InspectionEnv(batch_size=[3], obs="none", dt=10.0, max_steps=6, seed=0), SafetyFilter())
        start = TensorDict({"position": torch.tensor([[2.0, 0, 0], [60.0, 0, 0], [0, 80.0, 0]], dtype=F64),
                            "velocity": torch.zeros(3, 3, dtype=F64), "sun_angle": torch.zeros(3, 1, dtype=F64)}, [3])
        env.reset = lambda *args, **kwargs: reset_to(env, start.clone())
        sizes, rta = [], env.transform.rta
        monkeypatch.setattr(rta, "forward", lambda state, u, *a, f=rta.forward: sizes.append(len(state)) or f(state, u, *a))
        if not mark:
            monkeypatch.setattr(transform, "_past_end", lambda tensordict, n: None)
        policy = ControllerPolicy(lambda state: 0.5 * toward_chief_control(state))
        metrics = run_episodes(policy, env)[0]
        monkeypatch.undo()
        return metrics, sizes

    marked, sizes = episodes(True)
    assert sizes == [3] + [2] * 5 and marked["length"].tolist() == [1, 6, 6] and marked["crash"].tolist() == [1, 0, 0]
    unmarked, sizes = episodes(False)
    assert sizes == [3] * 6
    for key, value in marked.items():
        assert torch.equal(value, unmarked[key]), key


def test_reads_state_from_configured_keys():
    """Pointed at other keys (the lab's measured state), the filter reads those and not the true state."""
    env = TransformedEnv(InspectionEnv(batch_size=[1], obs="none", illumination=False, dt=1.0, seed=0),
                         SafetyFilter(position_key="measured_position", velocity_key="measured_velocity"))
    td = experiment_start(env)
    td["measured_position"] = torch.tensor([[10.5, 0.0, 0.0]], dtype=F64)  # pretend the sensor says: close
    td["measured_velocity"] = torch.tensor([[-0.2, 0.0, 0.0]], dtype=F64)
    td["action"] = torch.tensor([[-1.0, 0.0, 0.0]])
    out = env.step(td)
    assert out["next", "rta_intervened"].item()
    with pytest.raises(KeyError, match="measured_position"):
        env.step(experiment_start(env).set("action", torch.zeros(1, 3)))


def test_config_group_builds_through_the_factory():
    """conf/rta/*.yaml are transform specs: off builds nothing, on a SafetyFilter with its options, and an
    override of an option reaches the filter."""
    from omegaconf import OmegaConf

    from inspection.factory import build_transform

    off = OmegaConf.load("conf/rta/off.yaml")
    on = OmegaConf.load("conf/rta/on.yaml")
    assert build_transform(off) is None
    f = build_transform(on)
    assert isinstance(f, SafetyFilter) and f.rta.solver == "exact" and f.rta.discrete_dt is None
    on.discrete_dt = 0.2
    assert build_transform(on).rta.discrete_dt == 0.2


def _run_experiment_2(rta: bool, dt: float, discrete: bool):
    """Distances [steps] and flags over two orbits. Stepped by hand: from 10 m every point gets seen, the
    episode ends in success long before two orbits, and env.rollout would reset it."""
    steps = int(round(2 * ORBIT_PERIOD / dt))
    base = InspectionEnv(batch_size=[1], obs="none", illumination=False, dt=dt, max_steps=steps, seed=0)
    env = TransformedEnv(base, SafetyFilter(discrete_dt=dt if discrete else None)) if rta else base
    policy = LQRPolicy()
    td = experiment_start(env)
    distance, infeasible, crash = [], [], []
    for _ in range(steps):
        td = env.step(policy(td))
        nxt = td["next"]
        distance.append(nxt["position"].norm(dim=-1))
        crash.append(nxt["crash"])
        infeasible.append(nxt["rta_infeasible"] if rta else torch.zeros_like(nxt["crash"]))
        if not rta and nxt["crash"].any():
            break  # the unfiltered run only has to show the crash
        td = step_mdp(td)
    return torch.cat(distance), torch.cat(infeasible).any(), torch.cat(crash).any()


@pytest.mark.slow
def test_experiment_2_lqr_with_rta_holds_10m_for_two_orbits():
    """docs/lab.md initial state, dt = 10 s env with the discrete-time rows (the continuous rows leak at 10 s)."""
    d, infeasible, crash = _run_experiment_2(rta=True, dt=10.0, discrete=True)
    assert d.min() >= 10.0 - 1e-6
    assert d[-600:].max() < 10.5  # and the LQR keeps pushing it to the boundary
    assert not infeasible and not crash
    d, _, crash = _run_experiment_2(rta=False, dt=10.0, discrete=False)
    assert d.min() < 10.0 and crash  # the same LQR alone collides


@pytest.mark.slow
def test_experiment_2_lab_period():
    """The same at dt = 1 s with the reference's continuous-time rows (about 12k env steps)."""
    d, infeasible, crash = _run_experiment_2(rta=True, dt=1.0, discrete=False)
    assert d.min() >= 10.0 - 1e-6 and not infeasible and not crash
    d, _, crash = _run_experiment_2(rta=False, dt=1.0, discrete=False)
    assert d.min() < 10.0 and crash
