"""TeamSafetyFilter: the team filter (``inspection.rta.team.TeamRTA``) as a torchrl transform of the team env.

As :class:`inspection.rta.transform.SafetyFilter` does for one deputy: the policy writes
``("deputies", "action")``; before the team env steps, the filter reads every deputy's state and replaces the
action the env receives by the filtered one (the rollout keeps the policy's raw action, right for PPO), and
writes its record of the step into the step's output:

| key | shape, dtype | meaning |
|---|---|---|
| ``("deputies", "action_desired")`` | [B, M, 3] float64, N | each deputy's action as it came |
| ``("deputies", "action_applied")`` | [B, M, 3] float64, N | the filtered action the env received |
| ``("deputies", "rta_intervened")`` | [B, M, 1] bool | ‖desired − applied‖ > 1e-2 N for that deputy |
| ``("deputies", "h")`` | [B, M, 6] float64 | each deputy's six CBFs at the state protected (the worst case with a robust margin) |
| ``rta_infeasible`` | [B, 1] bool | a deputy's QP (decentralized) or the team's QP (centralized) had no point |
| ``h_pair`` | [B, M, M] float64 | the pair barriers h_ij (+inf on the diagonal) |

At reset they are zeros / False, and the barriers are those of the reset state.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from inspection.dynamics import U_MAX
from inspection.rta.cbf import barriers
from inspection.rta.robust import checked_options, margins
from inspection.rta.team import TeamRTA, pair_barrier
from inspection.env import GROUP

NUM_CBFS = 6


class TeamSafetyFilter(Transform):
    """Run time assurance for a team on the action path; see the module doc for the keys it writes.

    Args:
        mode: ``decentralized`` (each deputy's QP, teammates drifting: the reference) or ``centralized`` (one QP
            over the team's 3M controls), :class:`inspection.rta.team.TeamRTA`.
        rta: a ``TeamRTA``; default one built from ``mode`` and ``rta_kwargs``.
        position_key, velocity_key: the group's keys the protected state is read from, [B, M, 3] each (m, m/s;
            default the simulated ``position`` / ``velocity``; a lab loop can point them at measured keys).
        robust_position_margin, robust_velocity_margin: a bound on the error of each deputy's state read (m, m/s,
            >= 0): the filter protects the worst cases of ``TeamRTA.protected_states`` (0: the nominal filter).
        robust_std_key: a key of the group holding each deputy's 1σ [B, M, 2] (position m, velocity m/s; the lab's
            estimator writes ``estimate_std``), whose ``robust_sigmas`` multiples are added to the margins.
    """

    def __init__(self, mode: str = "decentralized", rta: TeamRTA | None = None, position_key: str = "position",
                 velocity_key: str = "velocity", robust_position_margin: float = 0.0,
                 robust_velocity_margin: float = 0.0, robust_std_key: str | None = None, robust_sigmas: float = 3.0,
                 **rta_kwargs):
        action_key = (GROUP, "action")
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        if rta is not None and rta_kwargs:
            raise ValueError(f"pass either rta or rta keyword arguments, got both (kwargs {sorted(rta_kwargs)})")
        for name, key in (("position_key", position_key), ("velocity_key", velocity_key)):
            if not isinstance(key, str) or not key:
                raise ValueError(f"{name} must name a key of the {GROUP!r} group (a str), got {key!r}")
        self.rta = rta if rta is not None else TeamRTA(mode=mode, **rta_kwargs)
        self.state_keys = ((GROUP, position_key), (GROUP, velocity_key))
        self.robust_margins, self.robust_std_key, self.robust_sigmas = checked_options(
            robust_position_margin, robust_velocity_margin, robust_std_key, robust_sigmas)
        if robust_std_key is not None and (not isinstance(robust_std_key, str) or not robust_std_key):
            raise ValueError(f"robust_std_key must name a key of the {GROUP!r} group (a str) or be None, got "
                             f"{robust_std_key!r}")

    def _margins(self, tensordict: TensorDictBase, shape) -> torch.Tensor | None:
        """Each deputy's margins [B, M, 2] (None: the nominal filter)."""
        if self.robust_std_key is None and self.robust_margins == (0.0, 0.0):
            return None
        std = None
        if self.robust_std_key is not None:
            std = tensordict.get((GROUP, self.robust_std_key), None)
            if std is None:
                raise KeyError(f"TeamSafetyFilter reads the robust margin's std from {(GROUP, self.robust_std_key)!r}, "
                               f"which is missing from the tensordict (the lab's StateEstimator(group=...) writes it)")
        return margins(shape, self.robust_margins, std, self.robust_sigmas, self.rta.A.device)

    def _states(self, tensordict: TensorDictBase) -> torch.Tensor:
        keys = tensordict.keys(include_nested=True)
        for key in self.state_keys:
            if key not in keys:
                raise KeyError(f"TeamSafetyFilter reads the team's state from {key!r}, which is missing from the "
                               f"tensordict (a team env's output holds ('deputies', 'position'/'velocity'))")
        return torch.cat([tensordict[key] for key in self.state_keys], -1).to(torch.float64)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action"))
        states = self._states(tensordict)
        B, M = states.shape[:2]
        u_des = action.to(torch.float64)
        out = self.rta(states, u_des, self._margins(tensordict, (B, M)))
        applied = out["action"]
        tensordict.set((GROUP, "action"), applied.to(action.dtype if action.dtype != torch.float64 else torch.float32))
        tensordict.set((GROUP, "action_desired"), u_des)
        tensordict.set((GROUP, "action_applied"), applied)
        tensordict.set((GROUP, "rta_intervened"), out["intervened"].unsqueeze(-1))
        tensordict.set((GROUP, "h"), out["h"])
        tensordict.set("rta_infeasible", out["infeasible"].reshape(B, 1))
        tensordict.set("h_pair", out["h_pair"])
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in ((GROUP, "action_desired"), (GROUP, "action_applied"), (GROUP, "rta_intervened"), (GROUP, "h"),
                    "rta_infeasible", "h_pair"):
            next_tensordict.set(key, tensordict.get(key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        states = self._states(tensordict_reset)
        B, M = states.shape[:2]
        zeros = lambda *s, dtype=torch.float64: torch.zeros(*s, dtype=dtype, device=states.device)  # noqa: E731
        tensordict_reset.set((GROUP, "action_desired"), zeros(B, M, 3))
        tensordict_reset.set((GROUP, "action_applied"), zeros(B, M, 3))
        tensordict_reset.set((GROUP, "rta_intervened"), zeros(B, M, 1, dtype=torch.bool))
        h = barriers(states.reshape(B * M, 6), self.rta.filters[0].cbfs)[0].reshape(B, M, NUM_CBFS)
        tensordict_reset.set((GROUP, "h"), h)
        tensordict_reset.set("rta_infeasible", zeros(B, 1, dtype=torch.bool))
        tensordict_reset.set("h_pair", pair_barrier(states, self.rta.pair)[0])
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B = observation_spec.shape
        group = observation_spec[GROUP]
        M = group.shape[-1]
        dev, f64 = observation_spec.device, torch.float64
        group["action_desired"] = Unbounded(shape=(*B, M, 3), dtype=f64, device=dev)
        group["action_applied"] = Bounded(-U_MAX, U_MAX, shape=(*B, M, 3), dtype=f64, device=dev)
        group["rta_intervened"] = Binary(n=1, shape=(*B, M, 1), dtype=torch.bool, device=dev)
        group["h"] = Unbounded(shape=(*B, M, NUM_CBFS), dtype=f64, device=dev)
        observation_spec["rta_infeasible"] = Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=dev)
        observation_spec["h_pair"] = Unbounded(shape=(*B, M, M), dtype=f64, device=dev)
        return observation_spec
