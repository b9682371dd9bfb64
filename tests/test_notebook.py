"""Notebook ergonomics: short reprs, ``_repr_html_``, named tables, a clean ``dir``."""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import driftswarm
from driftswarm.runtime.recorder import Recorder
from driftswarm.schema.codec import encode
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import Command, State
from tests.procs import ROOT

TWO = ROOT / "scenarios" / "two_agent_scale.toml"
RID = "t-notebook-run"
MAX_LINES = 12


@pytest.fixture()
def run(tmp_path: Path) -> driftswarm.RunData:
    """A run of 400 states of 2 agents written with the world's recorder."""
    d = tmp_path / RID
    d.mkdir()
    shutil.copy(TWO, d / "scenario.toml")
    (d / "meta.json").write_text(json.dumps({"run_id": RID, "mode": "lockstep",
                                             "exit_reason": "completed"}))
    keys = Keys(RID)
    rec = Recorder(d / "run.mcap")
    for k in range(400):
        t = 0.01 * k
        p = np.array([[10.0 + 0.1 * t, 0.0], [0.1 * t, 0.0]])
        rec.write(keys.world_state, encode(State(RID, k, t, (1, 2), p, final=k == 399)))
        for aid in (1, 2):
            rec.write(keys.agent_cmd(aid),
                      encode(Command(RID, aid, k, t, np.array([0.1, 0.0]), 0.0, k)))
    rec.close({"exit_reason": "completed"})
    return driftswarm.load_run(d)


def _short(text: str) -> None:
    lines = text.splitlines()
    assert 2 <= len(lines) <= MAX_LINES, text
    assert "array(" not in text and "\n [" not in text, text  # no array dumped
    assert len(text) < 1200, len(text)


def test_run_data_repr_is_short(run: driftswarm.RunData) -> None:
    text = repr(run)
    _short(text)
    assert RID in text and "states: 400 " in text and "2 agents" in text
    page = run._repr_html_()
    assert page.startswith("<div>") and "<table>" in page and RID in page
    assert len(page) < 2000


def test_prediction_repr_is_short(run: driftswarm.RunData) -> None:
    pred = driftswarm.predict(run.scenario)
    text = repr(pred)
    _short(text)
    assert "drift velocity" in text and "stable" in text
    assert html.escape(pred.stability_basis) in pred._repr_html_()


def test_analysis_repr_is_short(run: driftswarm.RunData) -> None:
    from driftswarm.analysis.analyze import analyze

    res = analyze(run)
    text = repr(res)
    _short(text)
    assert "measured" in text and "predicted" in text
    assert "<table>" in res._repr_html_()


def test_html_is_escaped() -> None:
    from driftswarm.schema.notebook import html as page

    out = page("<b>x</b>", [("a&b", "<script>")])
    assert "<script>" not in out and "&lt;script&gt;" in out and "&lt;b&gt;" in out


def test_to_pandas_is_named_and_still_unpacks(run: driftswarm.RunData) -> None:
    pytest.importorskip("pandas")
    tables = run.to_pandas()
    assert isinstance(tables, driftswarm.RunTables)
    states, events = tables
    assert states is tables.states and events is tables.events
    assert len(tables.states) == 400 * 2  # one row per (state, agent)


def test_dir_lists_the_public_names_only() -> None:
    names = dir(driftswarm)
    assert {"load_run", "load_scenario", "predict", "Prediction", "RunData", "RunTables",
            "Scenario", "ScenarioError"} <= set(names)
    assert not {"Any", "TYPE_CHECKING", "importlib", "Path", "annotations"} & set(names)
    for name in names:  # every listed name resolves
        assert getattr(driftswarm, name) is not None
    assert driftswarm.__version__
