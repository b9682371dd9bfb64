"""One owner per fact: a run's prediction is computed once (by the world, into
``prediction.json``) and read back by ``load_run``, ``analyze`` and the views; a run
recorded by another theory version, or without a prediction or a layout, still analyses,
with the prediction computed anew and the reason said."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.synthetic_run import synth_run
from driftswarm.analysis.analyze import analyze
from driftswarm.runtime.run_data import load_run
from driftswarm.schema.scenario import load_scenario
from driftswarm.theory.predict import THEORY_VERSION, Prediction, predict
from tests.procs import ROOT

SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_a_prediction_reads_back_from_its_json(path: Path) -> None:
    doc = predict(load_scenario(path)).to_json()
    assert doc["theory_version"] == THEORY_VERSION
    assert Prediction.from_json(json.loads(json.dumps(doc))).to_json() == doc


def test_segments_and_groups_read_back_from_their_json() -> None:
    text = (ROOT / "scenarios" / "paper_tree9.toml").read_text() + (
        '\n[[faults]]\nagent = 9\nkind = "dropout"\nat = 10.0\nuntil = 20.0\nneighbour = 8\n'
        '\n[[faults]]\nagent = 8\nkind = "dropout"\nat = 10.0\nuntil = 20.0\nneighbour = 9\n'
        '\n[[faults]]\nagent = 2\nkind = "rotation"\nat = 30.0\nvalue = 2.0\n')
    from driftswarm.schema.scenario import parse_scenario

    doc = predict(parse_scenario(text)).to_json()
    assert len(doc["segments"]) >= 3
    assert Prediction.from_json(json.loads(json.dumps(doc))).to_json() == doc


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_run(tmp_path_factory.mktemp("rp") / "run", n=12, processes=3, ticks=400)


def test_analyze_uses_the_recorded_prediction(small_run: Path) -> None:
    doc = json.loads((small_run / "prediction.json").read_text())
    assert doc["theory_version"] == THEORY_VERSION
    run = load_run(small_run)
    assert run.prediction_source == "recorded"
    # the run's own file is what is read: a (doctored) recorded velocity comes through
    doctored = dict(doc, velocity=[123.0, -4.5])
    (small_run / "prediction.json").write_text(json.dumps(doctored))
    try:
        res = analyze(load_run(small_run)).to_json()
        assert res["prediction_source"] == "recorded"
        assert res["predicted"]["velocity"] == [123.0, -4.5]
    finally:
        (small_run / "prediction.json").write_text(json.dumps(doc))


def test_another_theory_version_is_recomputed_and_said(small_run: Path) -> None:
    doc = json.loads((small_run / "prediction.json").read_text())
    (small_run / "prediction.json").write_text(json.dumps(dict(doc, theory_version=1,
                                                               velocity=[123.0, -4.5])))
    try:
        run = load_run(small_run)
        assert run.prediction_source == (f"recomputed: recorded by theory version 1, "
                                          f"installed {THEORY_VERSION}")
        res = analyze(run).to_json()
        assert res["predicted"]["velocity"] == doc["velocity"]  # computed anew
        assert res["prediction_source"].startswith("recomputed")
    finally:
        (small_run / "prediction.json").write_text(json.dumps(doc))


def test_a_recording_of_an_older_version_still_analyses(small_run: Path, tmp_path: Path) -> None:
    """No prediction.json and no recorded layout (``blocks``): the same analysis, from a
    prediction computed now and the layout from ``agents_per_process``."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(small_run, old)
    (old / "prediction.json").unlink()
    meta = json.loads((old / "meta.json").read_text())
    assert meta.pop("blocks")
    (old / "meta.json").write_text(json.dumps(meta))
    new_run, old_run = load_run(small_run), load_run(old)
    assert np.array_equal(new_run.positions, old_run.positions)
    assert old_run.prediction_source == "recomputed: the run recorded no prediction"
    a, b = analyze(new_run).to_json(), analyze(old_run).to_json()
    for key in ("velocity", "relative_positions", "velocity_error", "shape_error"):
        assert a[key] == b[key], key
    assert a["predicted"] == b["predicted"] | {"timing": a["predicted"]["timing"]}


def test_analyze_json_is_plain_json(small_run: Path) -> None:
    """``to_json()`` is the CLI's JSON as it stands: no numpy scalar needs a hook, and no
    NaN reaches strict JSON."""
    doc = analyze(load_run(small_run)).to_json()
    text = json.dumps(doc, allow_nan=False)  # raises TypeError on a numpy scalar
    assert json.loads(text) == doc
