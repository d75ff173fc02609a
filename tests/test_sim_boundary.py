"""The simulation boundary: production code imports no ``lightdome.sim`` (an import-linter contract), and
reaches the simulated world's truth through the plug-in loader of ``lightdome.models.truth``."""

from __future__ import annotations

import ast
import logging
import tomllib

import numpy as np
import pytest

from lightdome.models import truth
from tests.conftest import REPO

PRODUCTION = ["lightdome.rig", "lightdome.pipeline", "lightdome.render", "lightdome.web"]


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_the_contract_forbids_the_simulator_to_production_code():
    contracts = _pyproject()["tool"]["importlinter"]["contracts"]
    forbidding = [c for c in contracts if c["type"] == "forbidden" and "lightdome.sim" in c["forbidden_modules"]
                  and set(PRODUCTION) <= set(c["source_modules"])]
    assert forbidding, "pyproject.toml has no import-linter contract keeping lightdome.sim out of production code"


def test_no_production_module_names_the_simulator():
    """What lint-imports checks, cheaply: no import statement of lightdome.sim in production packages."""
    found = []
    for pkg in PRODUCTION:
        for path in (REPO / "services" / pkg.replace(".", "/")).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
                found += [f"{path.relative_to(REPO)}: {n}" for n in names
                          if n == "lightdome.sim" or n.startswith("lightdome.sim.")]
    assert found == []


def test_the_entry_point_names_the_default_plugin():
    eps = _pyproject()["project"]["entry-points"][truth.ENTRY_POINT_GROUP]
    assert eps == {"sim": truth.DEFAULT_PLUGIN}


class FakeTruth:
    """A plug-in whose scorer fails (a real error must surface, not read as 'no truth')."""

    def object_masks(self, capture_url, attrs, poses, frames):
        raise RuntimeError("scorer broke")

    def scan_transform(self, scan_path):
        return None

    def object_mesh(self, attrs):
        return None


@pytest.fixture
def loader(monkeypatch):
    truth._plugin_for.cache_clear()
    yield monkeypatch
    truth._plugin_for.cache_clear()


def test_an_explicit_setting_picks_the_plugin(loader):
    loader.setenv(truth.PLUGIN_ENV, "tests.test_sim_boundary:FakeTruth")
    assert isinstance(truth.truth_plugin(), FakeTruth)
    assert truth.truth_plugin() is truth.truth_plugin()  # loaded once
    loader.setenv(truth.PLUGIN_ENV, "lightdome.sim.scoring:SimTruth")
    from lightdome.sim.scoring import SimTruth

    plugin = truth.truth_plugin()
    assert isinstance(plugin, SimTruth) and isinstance(plugin, truth.Truth)
    assert {"can", "cloth", "dog", "can-ggx"} <= set(plugin.scenes())


def test_without_a_setting_the_entry_point_or_the_default_is_loaded(loader):
    loader.delenv(truth.PLUGIN_ENV, raising=False)
    assert type(truth.truth_plugin()).__name__ == "SimTruth"


def test_a_missing_plugin_gives_no_truth_logged_once(loader, caplog):
    loader.delenv(truth.PLUGIN_ENV, raising=False)
    loader.setattr(truth, "entry_points", lambda group: [])
    loader.setattr(truth, "DEFAULT_PLUGIN", "lightdome_no_such_simulator.scoring:Truth")
    with caplog.at_level(logging.WARNING, logger=truth.__name__):
        assert truth.truth_plugin() is None
        assert truth.truth_plugin() is None
    assert len([r for r in caplog.records if "no truth plug-in" in r.getMessage()]) == 1
    with pytest.raises(truth.TruthPluginError, match="no truth plug-in"):
        truth.require_truth()
    from lightdome.pipeline.stages import truth as scoring

    assert scoring.scan_truth("/nowhere/scan.ply") is None
    assert scoring.true_masks_for("/nowhere/c.zarr", None, np.arange(2)) is None


def test_truth_can_be_turned_off(loader):
    loader.setenv(truth.PLUGIN_ENV, "none")
    assert truth.truth_plugin() is None


def test_an_explicit_plugin_that_does_not_load_is_an_error(loader):
    for bad in ("lightdome_no_such_simulator:Truth", "tests.test_sim_boundary:NoSuchThing", "no-colon"):
        loader.setenv(truth.PLUGIN_ENV, bad)
        with pytest.raises(truth.TruthPluginError):
            truth.truth_plugin()


def test_an_error_in_a_scorer_surfaces(loader):
    loader.setenv(truth.PLUGIN_ENV, "tests.test_sim_boundary:FakeTruth")
    from lightdome.pipeline.stages import truth as scoring

    class Cap:
        attrs: dict = {}

        def measured_poses(self):
            return np.zeros((2, 4))

    with pytest.raises(RuntimeError, match="scorer broke"):
        scoring.true_masks_for("/nowhere/c.zarr", Cap(), np.arange(2))


def test_the_scan_truth_sidecar(tmp_path):
    scan = tmp_path / "o1.scan.ply"
    assert truth.scan_truth_path(scan) == tmp_path / "o1.scan.truth.json"
    assert truth.read_scan_truth(scan) is None
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    truth.scan_truth_path(scan).write_text(f'{{"object_from_scan": {T.tolist()}, "scene": "can"}}')
    st = truth.read_scan_truth(scan)
    np.testing.assert_array_equal(st.T, T)
    assert st.scene_name == "can" and st.path.endswith("o1.scan.truth.json")
    for bad in ("{not json", '{"T": [[1]]}', '{"object_from_scan": [[1, 0], [0, 1]]}'):
        truth.scan_truth_path(scan).write_text(bad)
        with pytest.raises(ValueError, match="scan truth"):
            truth.read_scan_truth(scan)
