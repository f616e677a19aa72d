"""SafetyFilter: the filter as a torchrl transform on the action path, for one deputy or a team.

The base env receives the filtered action, the rollout keeps the policy's; the step's output (``next``) gets the
record, zeros / False at reset (``h``: the reset state's):

- one deputy (``InspectionRTA``): ``action_desired``, ``action_applied`` [*B, 3] float64 N, ``rta_intervened``,
  ``rta_infeasible`` [*B, 1] bool, ``h`` [*B, K] float64 (no bias) at the state read;
- a team (``TeamRTA``): the same per deputy in the group ([B, M, ...], ``h`` at the state protected),
  ``rta_infeasible`` [B, 1], ``h_pair`` [B, M, M];
- filtered inside the env's hold (``SixDofRTA``, or ``filter_dt`` set; this transform sets the env's
  ``hold_filter``): ``action_applied`` the commands' mean ([B, 6] for 6-DOF), flags at any sub-step, ``h`` at the
  state read ([B, 10] for 6-DOF); a 6-DOF team: the team's keys.

The env decides which, once; no state is kept between calls but a held step's record. Why: docs/filter.md#output.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from inspection.attitude import action_box
from inspection.constants import GROUP, PAST_END, check_choice
from inspection.rta.attitude import AttitudeParams
from inspection.rta.cbf import barriers
from inspection.rta.filter import InspectionRTA
from inspection.rta.robust import checked_options, margins, worst_case_state
from inspection.rta.hold import FILTER_DT, MAX_SUBSTEPS, filtered_hold, hold_params, substeps
from inspection.rta.sixdof import NO_CENTRALIZED_ATTITUDE, SixDofRTA, turn_rate
from inspection.rta.team import MODES, TeamRTA, pair_barrier

RECORD_KEYS = ("action_desired", "action_applied", "rta_intervened", "rta_infeasible", "h")
TEAM_RECORD_KEYS = tuple((GROUP, key) for key in ("action_desired", "action_applied", "rta_intervened", "h")) + (
    "rta_infeasible", "h_pair")
NO_TEAM_HOLD = "filter_dt filters one deputy inside the env's hold; a team's filter runs once per step: leave it null"
TEAM_OPTIONS = ("pair_radius", "pair_weight", "max_iterations")  # TeamRTA's own keywords (unused by one deputy)
SINGLE_OPTIONS = ("compile_solver", "constraints", "extra_constraints")  # InspectionRTA's own (the team has six CBFs)
ATTITUDE_KEYS = ("quaternion", "angular_velocity")  # the sixdof task's state beside position and velocity
# an evaluation's filter settings (docs/filter.md "Filter settings")
SETTINGS = ("off", "on", *MODES)


class MissingKey(KeyError, ValueError):
    """A key the filter reads is missing: a ``KeyError`` and, for a command, a ``ValueError`` (one line,
    no traceback)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def safety_filter_of(env) -> SafetyFilter | None:
    """The :class:`SafetyFilter` on ``env``'s action path (a ``TransformedEnv``), None when there is none."""
    transforms = getattr(env, "transform", None)
    found = [t for t in (transforms.modules() if transforms is not None else ()) if isinstance(t, SafetyFilter)]
    return found[0] if found else None


def _past_end(tensordict: TensorDictBase, n: int) -> torch.Tensor | None:
    """[n] bool: the sub-envs the step's input marks ``PAST_END``, not filtered (docs/filter.md#output);
    None where none is."""
    ended = tensordict.get(PAST_END, None)
    if ended is not None and (ended.dtype != torch.bool or ended.numel() != n):
        raise ValueError(f"{PAST_END!r} marks each of the {n} sub-envs: a bool tensor of {n} entries, got "
                         f"{ended.dtype} of shape {list(ended.shape)}")
    return ended.reshape(n) if ended is not None and bool(ended.any()) else None


UNREAD = ("h", "h_pair")  # past the end: not computed, NaN (nothing reads them: ``_past_end``)


def _merged(running: Mapping, ended: torch.Tensor) -> dict:
    """The running sub-envs' outputs (``~ended``); for the ended ones zero thrust, no flags, NaN ``UNREAD``."""
    out = {}
    for key, value in running.items():
        out[key] = value.new_full((len(ended), *value.shape[1:]), math.nan if key in UNREAD else 0)
        out[key][~ended] = value
    return out


def resolved_settings(settings, mode: str | None = None) -> list[str]:
    """The distinct filters ``settings`` (each of ``SETTINGS``) evaluate, in order: ``off`` or ``on``
    (``mode`` None), else ``off`` or a mode (``on``: ``mode``)."""
    bad = [s for s in settings if s not in SETTINGS]
    if bad or isinstance(settings, str) or not list(settings):
        raise ValueError(f"rta_settings must list some of {list(SETTINGS)}, got {settings!r}")
    each = ["off" if s == "off" else ("on" if mode is None else mode if s == "on" else s) for s in settings]
    return list(dict.fromkeys(each))


class SafetyFilter(Transform):
    """The filter on an env's action path (module doc).

    ``position_key``, ``velocity_key``, ``action_key``: [*B, 3] m, m/s, N (a team's: in the group or full keys,
    [B, M, 3]). ``rta``: an ``InspectionRTA``, ``TeamRTA`` or ``SixDofRTA``, else built from ``mode`` (a team's) and
    ``rta_kwargs``. Robust margin: ``robust_position_margin`` m, ``robust_velocity_margin`` m/s plus ``robust_sigmas``
    times the 1σ [*B, 2] at ``robust_std_key``. ``filter_dt`` s: None filters once a step (a 6-DOF deputy: every
    FILTER_DT), a number inside the hold with ``hold_params`` unless ``params`` is given (not a translational team's;
    no robust margin).
    """

    def __init__(self, position_key: str = "position", velocity_key: str = "velocity", action_key: str = "action",
                 rta: InspectionRTA | TeamRTA | None = None, robust_position_margin: float = 0.0,
                 robust_velocity_margin: float = 0.0, robust_std_key: str | None = None, robust_sigmas: float = 3.0,
                 mode: str = "decentralized", filter_dt: float | None = None, **rta_kwargs):
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        if rta is not None and rta_kwargs:
            raise ValueError(f"pass either rta or rta keyword arguments, got both (kwargs {sorted(rta_kwargs)})")
        if rta is not None and not isinstance(rta, (InspectionRTA, TeamRTA, SixDofRTA)):
            raise ValueError(f"rta must be an InspectionRTA, a TeamRTA or a SixDofRTA, got {type(rta).__name__}")
        if filter_dt is not None and (isinstance(filter_dt, bool) or not isinstance(filter_dt, (int, float))
                                      or not 0 < filter_dt < math.inf):
            raise ValueError(f"filter_dt must be None or a positive number of seconds, got {filter_dt!r}")
        check_choice("mode", mode, MODES)
        self.mode, self._rta_kwargs = mode, dict(rta_kwargs)
        # one deputy, a team or a 6-DOF deputy, and whether the env's hold is filtered: decided by the env (module doc)
        self._team = self._attitude = None
        self._holding = False
        self.filter_dt, self._hold_record = None if filter_dt is None else float(filter_dt), None
        single = {k: v for k, v in rta_kwargs.items() if k not in TEAM_OPTIONS}
        self.rta = rta if rta is not None else InspectionRTA(**single)
        self._given = rta is not None
        self.position_key, self.velocity_key, self.action_key = position_key, velocity_key, action_key
        key = lambda k: k if isinstance(k, tuple) else (GROUP, k)  # noqa: E731
        self.team_keys = {"position": key(position_key), "velocity": key(velocity_key), "action": key(action_key),
                          "std": None if robust_std_key is None else key(robust_std_key)}
        self.robust_margins, self.robust_std_key, self.robust_sigmas = checked_options(
            robust_position_margin, robust_velocity_margin, robust_std_key, robust_sigmas)
        self._dtype = None  # the base env's action dtype, looked up once

    def _on_team(self, data) -> bool:
        """Whether the env is a team's (``data``: a tensordict or the observation spec), decided once."""
        if self._team is None:
            team = GROUP in data.keys()
            attitude = "quaternion" in (data[GROUP] if team else data).keys()
            if team and not attitude and not isinstance(self.rta, TeamRTA):
                self.rta = self._team_rta(data.device)
            if not team and isinstance(self.rta, TeamRTA):
                raise ValueError(f"rta is a TeamRTA, but the env is one deputy's (no {GROUP!r} group): pass an "
                                 "InspectionRTA or the filter's keywords")
            if attitude != isinstance(self.rta, SixDofRTA) and (self._given or not attitude):
                raise ValueError(f"rta is a {type(self.rta).__name__}, but the env's deputy is "
                                 f"{'6-DOF: pass a SixDofRTA' if attitude else 'translational: pass an InspectionRTA'}"
                                 " or the filter's keywords")
            if attitude and self._given and team != (self.rta.team is not None):
                raise ValueError(f"rta is a SixDofRTA {'without' if team else 'with'} a team, but the env is "
                                 f"{'a team' if team else 'one deputy'}'s")
            if team and not attitude and self.filter_dt is not None:
                raise ValueError(f"{NO_TEAM_HOLD}, got filter_dt={self.filter_dt}")
            if attitude or self.filter_dt is not None:
                self._hold_setup(data.device, attitude, team)
            self._team, self._attitude, self._holding = team, attitude, attitude or self.filter_dt is not None
        return self._team

    def _hold_setup(self, device, attitude: bool, team: bool = False) -> None:
        """The filter of the hold (class doc); sets the env's ``hold_filter`` to :meth:`_hold`."""
        if self.filter_dt is None:
            self.filter_dt = FILTER_DT
        if self.robust_std_key is not None or self.robust_margins != (0.0, 0.0) or (
                self.position_key, self.velocity_key) != ("position", "velocity"):
            raise ValueError("the filter inside the hold reads the env's own state (position, velocity): no robust "
                             f"margin or other keys, got robust_std_key={self.robust_std_key!r}, margins "
                             f"{self.robust_margins}, keys {self.position_key!r}, {self.velocity_key!r}")
        try:
            base = getattr(self.parent, "base_env", None)
        except AttributeError:  # no container: a transform used on its own
            base = None
        if base is None or not hasattr(base, "hold_filter"):
            raise ValueError("SafetyFilter filters inside the env's hold: put it on an InspectionEnv's action path "
                             "(TransformedEnv)")
        try:
            substeps(base.dt, self.filter_dt)
        except ValueError:
            raise ValueError(f"filter_dt must divide the env's step dt={base.dt} s into 1 to {MAX_SUBSTEPS} whole "
                             f"sub-steps, got {self.filter_dt}") from None
        if not self._given:
            options = {k: v for k, v in self._rta_kwargs.items() if k not in TEAM_OPTIONS}
            options.setdefault("params", hold_params(
                self.filter_dt, turn_rate(AttitudeParams()) if attitude else 0.0))
            rta = InspectionRTA(**options)
            pairs = TeamRTA(self.mode, options["params"], **{k: v for k, v in self._rta_kwargs.items()
                                                            if k in TEAM_OPTIONS}) if team else None
            self.rta = (SixDofRTA(rta, team=pairs) if attitude else rta).to(device if device is not None else "cpu")
        base.hold_filter = self._hold

    def _hold(self, state: torch.Tensor, action: torch.Tensor, sun_angle: torch.Tensor | None, dt: float):
        """The env's ``hold_filter``: ``filtered_hold``, its record kept for :meth:`_step`."""
        hold = filtered_hold(self.rta, state, action, sun_angle, dt, self.filter_dt)
        deputy = (lambda k: (GROUP, k)) if self._team else (lambda k: k)  # noqa: E731
        self._hold_record = {deputy("action_applied"): hold["action"], deputy("h"): hold["h"],
                             deputy("rta_intervened"): hold["intervened"].unsqueeze(-1),
                             "rta_infeasible": hold["infeasible"].unsqueeze(-1)}
        if self._team:
            self._hold_record["h_pair"] = hold["h_pair"]
        return hold["state"], hold["delta_v"].unsqueeze(-1)

    def _team_rta(self, device) -> TeamRTA:
        """The team filter of ``mode`` and the keywords (the single filter's own refused)."""
        if self._given:
            raise ValueError(f"SafetyFilter on a team env (the {GROUP!r} group) needs rta=TeamRTA(...) or the "
                             "filter's keywords, got an InspectionRTA")
        options = dict(self._rta_kwargs)
        if options.pop("solver", "exact") != "exact":
            raise ValueError(f"solver={self._rta_kwargs['solver']!r} is the single filter's backend; the team filter "
                             "solves exactly (solver=exact)")
        single_only = sorted(k for k in options if k in SINGLE_OPTIONS)
        if single_only:
            raise ValueError(f"{single_only} are the single filter's options; the team filter has the six CBFs and "
                             f"its pair rows (its own options: {list(TEAM_OPTIONS)})")
        return TeamRTA(self.mode, **options).to(device if device is not None else "cpu")

    def _layout(self) -> None:
        """Decide the layout from the env's spec before the first call needs it."""
        if self._team is None:
            try:
                parent = self.parent
            except AttributeError:  # no container yet
                parent = None
            if parent is not None:
                self._on_team(parent.observation_spec)

    @property
    def state_keys(self) -> tuple:
        """The keys :meth:`state` reads: position, velocity, the robust std if any; a 6-DOF
        deputy's ``ATTITUDE_KEYS`` and ``sun_angle``."""
        self._layout()
        keys = (self.position_key, self.velocity_key)
        if self._attitude:
            return (*keys, *ATTITUDE_KEYS, "sun_angle")
        return keys if self.robust_std_key is None else (*keys, self.robust_std_key)

    def state(self, tensordict) -> torch.Tensor:
        """The state [*B, 6] float64 this filter protects (worst-case under a robust margin) from
        ``tensordict`` or a mapping of :attr:`state_keys`; a 6-DOF deputy's [*B, 13]."""
        parts = []
        for key in (self.position_key, self.velocity_key, *(ATTITUDE_KEYS if self._attitude else ())):
            value = tensordict.get(key, None)
            if value is None:
                raise MissingKey(f"SafetyFilter reads the state from {key!r}, which is missing from the tensordict "
                               f"(keys: {sorted(map(str, tensordict.keys()))})")
            parts.append(value.to(torch.float64))
        state = torch.cat(parts, -1)
        return state if self._attitude else self._robust(tensordict, state)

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
                raise MissingKey(f"SafetyFilter reads the robust margin's std from {self.robust_std_key!r}, which is "
                               f"missing from the tensordict (keys: {sorted(map(str, tensordict.keys()))})")
        delta = margins(flat.shape[:1], self.robust_margins, std, self.robust_sigmas, flat.device)
        return worst_case_state(flat, delta[:, 0], delta[:, 1]).reshape(state.shape)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        team = self._team is not False and self._on_team(tensordict)
        if self._holding:  # the env filters at each sub-step (module doc); the policy's command, as given, is the record's
            self._hold_record = None
            key = self.team_keys["action"] if team else self.action_key
            tensordict.set((GROUP, "action_desired") if team else "action_desired", tensordict.get(key).to(torch.float64))
            return tensordict
        if team:
            return self._team_inv_call(tensordict)
        action = tensordict.get(self.action_key)
        state = self.state(tensordict)
        batch = action.shape[:-1]
        u_des = action.to(torch.float64)
        ended = _past_end(tensordict, batch.numel())
        flat, u_flat = state.reshape(-1, 6), u_des.reshape(-1, 3)
        if ended is None:
            out = self.rta(flat, u_flat)
        else:  # past the episode's end: zero thrust, no flags, no barriers
            out = _merged(self.rta(flat[~ended], u_flat[~ended]), ended)
        applied = out["action"].reshape(*batch, 3)
        # a float64 command (the lab's controllers) is rounded once to the action spec's dtype, as the env would
        tensordict.set(self.action_key, applied.to(self._action_dtype(action)))
        tensordict.set("action_desired", u_des)
        tensordict.set("action_applied", applied)
        tensordict.set("rta_intervened", out["intervened"].reshape(*batch, 1))
        tensordict.set("rta_infeasible", out["infeasible"].reshape(*batch, 1))
        tensordict.set("h", out["h"].reshape(*batch, len(self.rta.cbfs)))
        return tensordict

    def project(self, inputs, u_des: torch.Tensor) -> torch.Tensor:
        """The filtered action [*B, 3] float64 N of ``u_des`` [*B, 3] N at the state of
        ``inputs``, differentiable in ``u_des`` through the QP's active set
        (docs/training.md#ways-to-learn-with-the-filter); a team's: ``u_des`` [*B, M, 3], ``inputs`` the group's."""
        self._layout()  # the env decides (module doc), before its first reset
        if self._team and self._attitude:
            raise ValueError(f"{NO_CENTRALIZED_ATTITUDE}: it has no projection of the policy's action")
        if self._team:
            M = u_des.shape[-2]
            states = torch.cat([inputs.get(key) for key in self.state_keys[:2]], -1).to(torch.float64).reshape(-1, M, 6)
            std = {} if self.robust_std_key is None else {self.team_keys["std"]: inputs.get(self.robust_std_key)}
            margins = self._margins(std, states.shape[:2])
            return self.rta(states, u_des.to(torch.float64).reshape(-1, M, 3), margins)["action"].reshape(u_des.shape)
        state, batch, n = self.state(inputs), u_des.shape[:-1], u_des.shape[-1]
        args = (inputs["sun_angle"].to(torch.float64).reshape(-1, 1),) if self._attitude else ()
        return self.rta(state.reshape(-1, state.shape[-1]), u_des.to(torch.float64).reshape(-1, n),
                        *args)["action"].reshape(*batch, n)

    def _action_dtype(self, action: torch.Tensor) -> torch.dtype:
        if self._dtype is None:
            parent = self.parent
            try:
                self._dtype = parent.full_action_spec[self.action_key].dtype if parent is not None else action.dtype
            except (KeyError, AttributeError):
                self._dtype = action.dtype
        return self._dtype

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._holding:
            if self._hold_record is None:
                raise RuntimeError("the env's step flew no filtered hold: its hold_filter is not this SafetyFilter's")
            desired = (GROUP, "action_desired") if self._team else "action_desired"
            for key, value in {desired: tensordict.get(desired), **self._hold_record}.items():
                next_tensordict.set(key, value)
            self._hold_record = None
            return next_tensordict
        for key in TEAM_RECORD_KEYS if self._team else RECORD_KEYS:
            next_tensordict.set(key, tensordict.get(key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._on_team(tensordict_reset):
            return self._team_reset(tensordict_reset)
        batch = tensordict_reset.batch_size
        dev = tensordict_reset.device
        zeros = lambda *s, dtype=torch.float64: torch.zeros(*batch, *s, dtype=dtype, device=dev)  # noqa: E731
        n = 6 if self._attitude else 3
        tensordict_reset.set("action_desired", zeros(n))
        tensordict_reset.set("action_applied", zeros(n))
        tensordict_reset.set("rta_intervened", zeros(1, dtype=torch.bool))
        tensordict_reset.set("rta_infeasible", zeros(1, dtype=torch.bool))
        if self._attitude:
            state, sun = self.state(tensordict_reset).reshape(-1, 13), tensordict_reset["sun_angle"].reshape(-1, 1)
            tensordict_reset.set("h", self.rta(state, state.new_zeros(state.shape[0], 6), sun)["h"].reshape(*batch, -1))
            return tensordict_reset
        try:
            state = self.state(tensordict_reset)
            h = barriers(state.reshape(-1, 6), self.rta.cbfs, gradient=False)[0].reshape(*batch, len(self.rta.cbfs))
        except KeyError:
            h = zeros(len(self.rta.cbfs))  # the measured keys of a lab loop may appear only after the first step
        tensordict_reset.set("h", h)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """The record's specs (module doc): a deputy's at [*B] at the root, a team's at [*B, M] in the group."""
        team = self._on_team(observation_spec)
        B, dev, f64 = observation_spec.shape, observation_spec.device, torch.float64
        deputy = observation_spec[GROUP] if team else observation_spec
        shape = (*B, deputy.shape[-1]) if team else B  # a deputy's dims
        box = action_box(6 if self._attitude else 3, f64, dev).expand(*shape, -1).clone()  # N, a 6-DOF's then N·m
        deputy["action_desired"] = Unbounded(shape=box.shape, dtype=f64, device=dev)
        deputy["action_applied"] = Bounded(-box, box, dtype=f64, device=dev)
        deputy["rta_intervened"] = Binary(n=1, shape=(*shape, 1), dtype=torch.bool, device=dev)
        observation_spec["rta_infeasible"] = Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=dev)
        deputy["h"] = Unbounded(shape=(*shape, self._h_size()), dtype=f64, device=dev)
        if team:
            observation_spec["h_pair"] = Unbounded(shape=(*shape, shape[-1]), dtype=f64, device=dev)
        return observation_spec

    def _h_size(self) -> int:
        if self._attitude:
            return len(self.rta.translation.cbfs) + 4  # 4: rates, Sun
        return len((self.rta.filters[0] if self._team else self.rta).cbfs)

    def _margins(self, tensordict: TensorDictBase, shape) -> torch.Tensor | None:
        """Each deputy's margins [B, M, 2] (None: the nominal filter)."""
        if self.robust_std_key is None and self.robust_margins == (0.0, 0.0):
            return None
        std = None
        if self.robust_std_key is not None:
            std = tensordict.get(self.team_keys["std"], None)
            if std is None:
                raise MissingKey(f"SafetyFilter reads the robust margin's std from {self.team_keys['std']!r}, which "
                               "is missing from the tensordict (the lab's StateEstimator(group=...) writes it)")
        return margins(shape, self.robust_margins, std, self.robust_sigmas, self.rta.A.device)

    def _team_states(self, tensordict: TensorDictBase) -> torch.Tensor:
        keys = tensordict.keys(include_nested=True)
        parts = (self.team_keys["position"], self.team_keys["velocity"],
                 *((GROUP, k) for k in (ATTITUDE_KEYS if self._attitude else ())))
        for key in parts:
            if key not in keys:
                raise MissingKey(f"SafetyFilter reads the team's state from {key!r}, which is missing from the "
                               f"tensordict (a team env's output holds ('{GROUP}', 'position'/'velocity'))")
        return torch.cat([tensordict[key] for key in parts], -1).to(torch.float64)

    def _team_inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = self.team_keys["action"]
        action = tensordict.get(key)
        states = self._team_states(tensordict)
        B, M = states.shape[:2]
        u_des = action.to(torch.float64)
        margins_ = self._margins(tensordict, (B, M))
        ended = _past_end(tensordict, B)
        if ended is None:
            out = self.rta(states, u_des, margins_)
        else:  # teams past their episode's end: zero thrust, no flags, no barriers
            run = ~ended
            out = _merged(self.rta(states[run], u_des[run], None if margins_ is None else margins_[run]), ended)
        applied = out["action"]
        tensordict.set(key, applied.to(action.dtype if action.dtype != torch.float64 else torch.float32))
        tensordict.set((GROUP, "action_desired"), u_des)
        tensordict.set((GROUP, "action_applied"), applied)
        tensordict.set((GROUP, "rta_intervened"), out["intervened"].unsqueeze(-1))
        tensordict.set((GROUP, "h"), out["h"])
        tensordict.set("rta_infeasible", out["infeasible"].reshape(B, 1))
        tensordict.set("h_pair", out["h_pair"])
        return tensordict

    def _team_reset(self, tensordict_reset: TensorDictBase) -> TensorDictBase:
        states = self._team_states(tensordict_reset)
        B, M, n = *states.shape[:2], 6 if self._attitude else 3
        zeros = lambda *s, dtype=torch.float64: torch.zeros(*s, dtype=dtype, device=states.device)  # noqa: E731
        if self._attitude:  # the barriers of the reset state, as the filter reads them
            out = self.rta(states, zeros(B, M, 6), tensordict_reset["sun_angle"].to(torch.float64))
            h, h_pair = out["h"], out["h_pair"]
        else:
            cbfs = self.rta.filters[0].cbfs
            h = barriers(states.reshape(B * M, 6), cbfs, gradient=False)[0].reshape(B, M, len(cbfs))
            h_pair = pair_barrier(states, self.rta.pair, gradient=False)[0]
        tensordict_reset.set((GROUP, "action_desired"), zeros(B, M, n))
        tensordict_reset.set((GROUP, "action_applied"), zeros(B, M, n))
        tensordict_reset.set((GROUP, "rta_intervened"), zeros(B, M, 1, dtype=torch.bool))
        tensordict_reset.set((GROUP, "h"), h)
        tensordict_reset.set("rta_infeasible", zeros(B, 1, dtype=torch.bool))
        tensordict_reset.set("h_pair", h_pair)
        return tensordict_reset
