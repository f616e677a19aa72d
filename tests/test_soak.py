"""The soak (benchmarks/soak.py) at a small size: a population and a team run killed at random moments by
SIGKILL, SIGTERM and SIGUSR1 and relaunched, each finishing with every TensorBoard step once and no temporary
file; and the soak's check catches a step twice and a step missing (so a green soak means something)."""

import importlib.util
import shutil
from pathlib import Path

import pytest

SPEC = importlib.util.spec_from_file_location("soak", Path(__file__).resolve().parents[1] / "benchmarks" / "soak.py")
soak = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(soak)


@pytest.mark.integration
def test_killed_and_relaunched_runs_lose_nothing(tmp_path):
    total = 24 * soak.BATCH  # long enough that three signals land before the run ends
    assert soak.main(["--kills", "3", "--total-steps", str(total), "--root", str(tmp_path), "--seed", "1",
                      "--max-delay", "8"]) == 0
    team = tmp_path / "team"
    assert soak.check("team", team, total) == []
    # the check can fail: a budget it did not train is missing steps, a copied event file repeats every step
    assert any("missing" in p for p in soak.check("team", team, total + soak.BATCH))
    events = sorted(team.glob("events.out.tfevents.*"))[0]
    shutil.copy(events, team / (events.name + ".copy"))
    assert any("steps twice" in p for p in soak.check("team", team, total))
    (team / "checkpoints" / "last.pt.tmp123").write_bytes(b"")
    assert any("temporary files left" in p for p in soak.check("team", team, total))
