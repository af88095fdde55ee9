"""The step graph declared once (``flows/pipeline.py``): a table in run order, what a config runs
and why the rest does not, the sideways hand-over and the checkpoint declared, and the README's
picture drawn from the same edges."""

import re

import pytest

from flows.config import ROOT, compose
from flows.pipeline import GROUPS, NETWORK, plan, step_named
from tests.flows.conftest import SMALL

STEPS = [s for g in GROUPS for s in g.steps]


def test_every_step_comes_after_its_upstream_steps_and_its_hand_over_target_after_it():
    seen: set[str] = set()
    for step in STEPS:
        assert set(step.upstream) <= seen, (step.name, step.upstream)
        seen.add(step.name)
    poses = next(s for s in STEPS if s.name == "poses")
    assert poses.hands_to == ("tsdf",)  # the live TSDF volume, through ctx.pending["tsdf"]
    assert [s.name for s in STEPS if s.hands_to] == ["poses"]


def test_the_network_steps_declare_the_checkpoint_and_only_they_do():
    assert {s.name for s in STEPS if "checkpoint" in s.needs} == {s.name for s in NETWORK.steps}
    assert all(callable(s.version) for s in NETWORK.steps)  # the weights' or network config's digest


@pytest.mark.parametrize("overrides, steps, not_run", [
    (["network.checkpoint=null"], 9, {"network": "network.checkpoint=null"}),
    (["segmenter=none", "network.checkpoint=null"], 4,
     {"segment, masks, labels, mask_agreement": "segmenter=none", "network": "network.checkpoint=null"}),
    (["segmenter=none"], 4, {"segment, masks, labels, mask_agreement": "segmenter=none",
                             "network": "it reads the semantic steps' masks, which did not run (segmenter=none)"}),
    ([], 15, {}),
])  # fmt: skip
def test_a_config_runs_the_steps_its_predicates_allow_and_says_why_not_the_others(overrides, steps, not_run):
    p = plan(compose(overrides))
    assert len(p.steps) == steps and p.skipped == not_run
    assert p.names[:4] == ("frames", "poses", "tsdf", "score")


def test_a_missing_checkpoint_fails_when_the_plan_is_made(tmp_path):
    with pytest.raises(FileNotFoundError, match="no-such.pt"):
        plan(compose([f"network.checkpoint={tmp_path / 'no-such.pt'}"]))


def test_step_named_gives_the_step_of_this_configs_graph():
    assert step_named("tsdf", compose(SMALL)).upstream == ("frames", "poses")
    assert step_named("decode", compose([])).upstream == ("net_inputs", "dot")  # the shipped checkpoint has 2D
    with pytest.raises(KeyError, match="decode"):
        step_named("decode", compose(SMALL))  # network.checkpoint=null: no network step in the graph


def test_the_readme_picture_has_the_tables_edges():
    text = open(f"{ROOT}/README.md").read()
    chart = text.split("```mermaid", 1)[1].split("```", 1)[0]
    drawn = set()
    for sources, target in re.findall(r"^\s*([\w &]+?)\s*-->\s*(\w+)\s*$", chart, flags=re.M):
        drawn |= {(s.strip(), target) for s in sources.split("&")}
    declared = {(u, s.name) for s in STEPS for u in s.upstream if s.in_graph(compose([]))}
    assert drawn == declared
    assert re.search(r"poses\s*-\.->\|live volume\|\s*tsdf", chart)  # the hand-over, drawn apart
