"""SafetyFilter: the ASIF filter as a torchrl transform on the action path of a ``TransformedEnv``.

The policy writes ``action``; before the base env steps, the filter reads the state it protects from its own
keys (default the true ``position`` / ``velocity``; the lab's closed loop points it at measured keys) and
replaces the action the base env receives by the filtered one. ``TransformedEnv`` runs the inverse on a
shallow copy, so the rollout keeps the policy's raw ``action`` (right for PPO log-probabilities), and the
filter's record of the step is written into the step's output (``next``):

| key | shape, dtype | meaning |
|---|---|---|
| ``action_desired`` | [*B, 3] float64, N | the policy's action as it came |
| ``action_applied`` | [*B, 3] float64, N | the filtered action the base env received (before its cast to the action spec's dtype) |
| ``rta_intervened`` | [*B, 1] bool | ‖action_desired − action_applied‖ > 1e-2 N |
| ``rta_infeasible`` | [*B, 1] bool | the QP had no feasible point; ``action_applied`` is the least-violation control |
| ``h`` | [*B, K] float64 | the K constraints' h (the filter's order: h1..h6 for the paper's set; no bias) at the state the filter read for this step |

At reset they are zeros / False, and ``h`` is that of the reset state. How: ``_inv_call`` computes
everything and writes it into the shallow copy it was given; torchrl passes that same copy to ``_step``,
which moves the record into the step's output. No state is kept in the transform between calls.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from inspection.dynamics import U_MAX
from inspection.rta.cbf import barriers
from inspection.rta.filter import InspectionRTA
from inspection.rta.robust import checked_options, margins, worst_case_state

RECORD_KEYS = ("action_desired", "action_applied", "rta_intervened", "rta_infeasible", "h")


class SafetyFilter(Transform):
    """Run time assurance on the action path; see the module doc for the keys it writes.

    Args:
        position_key, velocity_key: where the protected state is read, [*B, 3] each (m, m/s).
        action_key: the action the policy writes and the base env reads.
        rta: an ``InspectionRTA``; default one built from ``rta_kwargs`` (e.g. ``solver="exact"``,
            ``discrete_dt=10.0`` to close the sampled-data leak of a 10 s step).
        robust_position_margin, robust_velocity_margin: a bound on the error of the state read (m, m/s, ≥ 0):
            the filter protects the worst-case state of ``inspection.rta.robust`` instead (0: the nominal filter).
        robust_std_key: a key holding the read state's 1σ [*B, 2] (position m, velocity m/s; the lab's state
            estimator writes ``estimate_std``), whose ``robust_sigmas`` multiples are added to the margins.
    """

    def __init__(
        self,
        position_key: str = "position",
        velocity_key: str = "velocity",
        action_key: str = "action",
        rta: InspectionRTA | None = None,
        robust_position_margin: float = 0.0,
        robust_velocity_margin: float = 0.0,
        robust_std_key: str | None = None,
        robust_sigmas: float = 3.0,
        **rta_kwargs,
    ):
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        if rta is not None and rta_kwargs:
            raise ValueError(f"pass either rta or rta keyword arguments, got both (kwargs {sorted(rta_kwargs)})")
        self.rta = rta if rta is not None else InspectionRTA(**rta_kwargs)
        self.position_key, self.velocity_key, self.action_key = position_key, velocity_key, action_key
        self.robust_margins, self.robust_std_key, self.robust_sigmas = checked_options(
            robust_position_margin, robust_velocity_margin, robust_std_key, robust_sigmas)
        self._dtype = None  # the base env's action dtype, looked up once

    def _state(self, tensordict: TensorDictBase) -> torch.Tensor:
        parts = []
        for key in (self.position_key, self.velocity_key):
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(
                    f"SafetyFilter reads the state from {key!r}, which is missing from the tensordict "
                    f"(keys: {sorted(map(str, tensordict.keys()))})"
                )
            parts.append(value.to(torch.float64))
        state = torch.cat(parts, -1)
        return self._robust(tensordict, state)

    def _robust(self, tensordict: TensorDictBase, state: torch.Tensor) -> torch.Tensor:
        """The worst-case state of the margins (the state itself without any)."""
        position, velocity = self.robust_margins
        if self.robust_std_key is None and position == 0.0 and velocity == 0.0:
            return state
        flat = state.reshape(-1, 6)
        std = None
        if self.robust_std_key is not None:
            std = tensordict.get(self.robust_std_key, None)
            if std is None:
                raise KeyError(f"SafetyFilter reads the robust margin's std from {self.robust_std_key!r}, which is "
                               f"missing from the tensordict (keys: {sorted(map(str, tensordict.keys()))})")
        delta = margins(flat.shape[:1], self.robust_margins, std, self.robust_sigmas, flat.device)
        return worst_case_state(flat, delta[:, 0], delta[:, 1]).reshape(state.shape)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        state = self._state(tensordict)
        batch = action.shape[:-1]
        u_des = action.to(torch.float64)
        out = self.rta(state.reshape(-1, 6), u_des.reshape(-1, 3))
        applied = out["action"].reshape(*batch, 3)
        # the base env gets its action spec's dtype (float32 here), whatever the policy wrote: a float64
        # command (the lab's controllers) is filtered in float64 and rounded once, as the env would round it
        tensordict.set(self.action_key, applied.to(self._action_dtype(action)))
        tensordict.set("action_desired", u_des)
        tensordict.set("action_applied", applied)
        tensordict.set("rta_intervened", out["intervened"].reshape(*batch, 1))
        tensordict.set("rta_infeasible", out["infeasible"].reshape(*batch, 1))
        tensordict.set("h", out["h"].reshape(*batch, len(self.rta.cbfs)))
        return tensordict

    def _action_dtype(self, action: torch.Tensor) -> torch.dtype:
        if self._dtype is None:
            parent = self.parent
            try:
                self._dtype = parent.full_action_spec[self.action_key].dtype if parent is not None else action.dtype
            except (KeyError, AttributeError):
                self._dtype = action.dtype
        return self._dtype

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # ``tensordict`` is the copy _inv_call wrote into (see the module doc)
        for key in RECORD_KEYS:
            next_tensordict.set(key, tensordict.get(key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        dev = tensordict_reset.device
        zeros = lambda *s, dtype=torch.float64: torch.zeros(*batch, *s, dtype=dtype, device=dev)  # noqa: E731
        tensordict_reset.set("action_desired", zeros(3))
        tensordict_reset.set("action_applied", zeros(3))
        tensordict_reset.set("rta_intervened", zeros(1, dtype=torch.bool))
        tensordict_reset.set("rta_infeasible", zeros(1, dtype=torch.bool))
        try:
            state = self._state(tensordict_reset)
            h = barriers(state.reshape(-1, 6), self.rta.cbfs)[0].reshape(*batch, len(self.rta.cbfs))
        except KeyError:
            h = zeros(len(self.rta.cbfs))  # the measured keys of a lab loop may appear only after the first step
        tensordict_reset.set("h", h)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B = observation_spec.shape
        dev = observation_spec.device
        f64 = torch.float64
        observation_spec["action_desired"] = Unbounded(shape=(*B, 3), dtype=f64, device=dev)
        observation_spec["action_applied"] = Bounded(-U_MAX, U_MAX, shape=(*B, 3), dtype=f64, device=dev)
        observation_spec["rta_intervened"] = Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=dev)
        observation_spec["rta_infeasible"] = Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=dev)
        observation_spec["h"] = Unbounded(shape=(*B, len(self.rta.cbfs)), dtype=f64, device=dev)
        return observation_spec
