"""The README is a front door: short, and its snippets do what their comments say."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def snippets(heading: str) -> list[str]:
    text = README.read_text()
    section = re.search(rf"^## {heading}\n(.*?)(?=^## )", text, re.S | re.M)
    assert section, f"the README's '{heading}' section is gone"
    return re.findall(r"```python\n(.*?)```", section.group(1), re.S)


def test_the_readme_is_a_front_door():
    assert len(README.read_text().splitlines()) <= 200


def test_the_python_snippet_returns_100_filtered_steps_for_64_deputies(capsys):
    namespace = {}
    exec(compile(snippets("In Python")[0], str(README), "exec"), namespace)
    rollout = namespace["rollout"]
    assert tuple(rollout.batch_size) == (64, 100)
    assert "rta_intervened" in rollout["next"].keys()  # the filter the snippet composed is in the loop
    assert not rollout["next", "crash"].any()  # and it holds: random thrust, no deputy inside the chief's 10 m
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[0].startswith("tensor(") and rollout["next", "num_inspected"].shape == (64, 100, 1)


def test_the_policy_snippet_rebuilds_a_shipped_nncs_env():
    from inspection import POLICIES_DIR

    code = snippets("In Python")[1].replace('"outputs/train/<date>/<run>"', repr(str(POLICIES_DIR / "best_all.pt")))
    namespace = {}
    exec(compile(code, str(README), "exec"), namespace)
    td = namespace["env"].reset()
    assert td["observation"].shape == (8, 11) and "rta_intervened" not in namespace["unfiltered"].reset().keys()


def test_the_gymnasium_snippet_makes_the_env():
    namespace = {}
    exec(compile(snippets("Gymnasium and other RL libraries")[0], str(README), "exec"), namespace)
    observation, info = namespace["env"].reset(seed=0)
    assert observation.shape == (11,) and namespace["env"].spec.max_episode_steps is not None
