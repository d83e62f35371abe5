"""The numbers the documents state about the presets and the test suite agree with their one
source: the presets' step counts (epc.config) and the suite's collected tests."""
import os
import re

import pytest
from conftest import COLLECTED

from epc import config as cfg

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TESTS = os.path.join(ROOT, "tests")


def read(*parts):
    with open(os.path.join(ROOT, *parts)) as f:
        return f.read()


def documents():
    """README, docs/*.md and the epc sources, each as one line of text (wrapping undone)."""
    paths = ["README.md"] + [os.path.join("docs", f) for f in sorted(os.listdir(os.path.join(ROOT, "docs")))
                             if f.endswith(".md")]
    for folder, _, files in os.walk(os.path.join(ROOT, "epc")):
        paths += [os.path.relpath(os.path.join(folder, f), ROOT) for f in sorted(files) if f.endswith(".py")]
    return {p: " ".join(read(p).split()) for p in paths}


def total_steps(preset):
    return sum(s.steps for s in cfg.preset(preset).stages)


def test_the_readme_gives_the_default_runs_stages():
    text = " ".join(read("README.md").split())
    d = [s.steps for s in cfg.preset("default").stages]
    assert d[2] == d[4] and d[3] == d[5]   # the two rounds alike, as the sentence says
    stated = re.search(r"stage 1 \(DepthNet \+ MotionNet, ([\d,]+) steps\), stage 2 \(OptFlowNet from the images, "
                       r"([\d,]+) steps\), then two rounds of 3a \([^)]*, ([\d,]+) steps\) and 3b \([^)]*, ([\d,]+) "
                       r"steps\)", text)
    assert stated, "README: the main job's sentence on its stages"
    assert [int(v.replace(",", "")) for v in stated.groups()] == d[:4]


def test_every_stated_ratio_of_the_long_presets_steps_is_the_presets():
    long, default = total_steps("synthetic-long"), total_steps("default")
    found = 0
    for path, text in documents().items():
        for ratio, a, b in re.findall(r"(\d+\.\d)x the steps \(([\d,]+) against ([\d,]+)", text):
            assert (float(ratio), int(a.replace(",", "")), int(b.replace(",", ""))) == \
                (round(long / default, 1), long, default), path
            found += 1
    assert found >= 1
    for path, text in documents().items():   # no other wording of the ratio
        assert not re.search(r"(about|some) (\d|three|four)\w*x? (times )?the steps", text), path


def test_the_suites_size_is_stated_once_and_is_the_collected_count(request):
    stated = re.findall(r"`python -m pytest` \(([\d,]+) tests[,)]", " ".join(read("docs", "timings.md").split()))
    assert len(stated) == 1
    for path, text in documents().items():
        if path != os.path.join("docs", "timings.md"):
            assert not re.search(r"\b\d[\d,]* tests\b", text), f"{path} states a test count"
    whole = [os.path.abspath(a) for a in request.config.args] in ([TESTS], [ROOT]) and \
        not request.config.getoption("keyword") and not request.config.getoption("markexpr")
    if not whole:
        pytest.skip("the count is checked when the whole suite runs")
    assert int(stated[0].replace(",", "")) == request.config.stash[COLLECTED]
