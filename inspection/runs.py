"""Run folders of the Hydra entry points: names that paste into overrides and never collide.

Names. A run folder is ``<time>-<id>_<overrides>`` (``conf/*.yaml``, ``hydra.run.dir``), e.g.
``outputs/train/2026-12-13/20-51-14-3fa2c1_obs-all_seed-3``: ``<id>`` is random per launch, so two
launches in the same second never share a folder, and the overrides are spelled with ``-`` and ``_``
only, so that the printed path pastes into ``run=`` and ``train.resume=`` unquoted (Hydra's own
``override_dirname`` holds ``=`` and ``,``, which its override parser rejects). The resolvers the
configs use are registered by :func:`register_resolvers`, which every entry module calls before its
``@hydra.main`` (and so does every worker process that imports it, as joblib's and submitit's do):

- ``${inspection.run_id:}``: 6 random hex digits, drawn once per launch (cached, as Hydra's ``now``);
- ``${inspection.join:a,b,...}``: the non-empty parts made path-safe and joined with ``_``.
"""

from __future__ import annotations

import hashlib
import re
import secrets
from pathlib import Path

from omegaconf import OmegaConf

MAX_NAME = 120  # characters of a folder name (file systems allow 255 bytes)
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


# ------------------------------------------------------------------- names
def path_safe(text: str) -> str:
    """``text`` with only letters, digits, ``.``, ``_`` and ``-``: ``+obs-all`` -> ``obs-all``; never hidden."""
    text = _UNSAFE.sub("-", re.sub(r"[+~'\"]", "", str(text)))
    text = re.sub(r"-{2,}", "-", text).strip("-_.")
    if len(text) > MAX_NAME:  # keep it unique: a digest of the whole stands in for the cut tail
        text = text[: MAX_NAME - 7] + "-" + hashlib.sha1(text.encode()).hexdigest()[:6]
    return text


def join_name(*parts) -> str:
    return "_".join(p for p in (path_safe(part) for part in parts if part is not None) if p)


def register_resolvers() -> None:
    """Register the ``inspection.*`` resolvers of ``conf/`` (idempotent)."""
    OmegaConf.register_new_resolver("inspection.run_id", lambda: secrets.token_hex(3), use_cache=True, replace=True)
    OmegaConf.register_new_resolver("inspection.join", join_name, replace=True)


def shown(path: str | Path) -> str:
    """``path`` relative to the working directory when it lies below it (as a user would type it)."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)
