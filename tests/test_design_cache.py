"""The design cache: the cached and the recomputed design decide the same plans, bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from controller.interpolation import InterpolationMPC
from controller.interpolation_design import design
from controller.scenario import load_scenario
from network import design_cache
from network.cli import main

SYSTEMS = Path(__file__).resolve().parent / "systems"


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NCS_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _plans(ctrl: InterpolationMPC, states: list[np.ndarray]) -> list:
    out = []
    for x in states:
        p = ctrl.step(0, x).plan
        out.append((p.inputs.tobytes(), p.nominal.tobytes(), p.lam.tobytes(),
                    tuple(G.tobytes() for G in (p.G or ())), tuple(g.tobytes() for g in (p.g or ()))))
    return out


@pytest.mark.parametrize("spec", ["ch2-event", str(SYSTEMS / "triple-integrator.toml")])
def test_cached_and_recomputed_designs_give_the_same_plans(spec, cache):
    scn = load_scenario(spec)
    d1, key, hit1 = design_cache.cached_design(scn)
    d2, key2, hit2 = design_cache.cached_design(scn)
    assert (hit1, hit2) == (False, True) and key == key2
    fresh = InterpolationMPC(design(scn), scn.controller)  # a fresh machine: recomputed
    cached = InterpolationMPC.from_scenario(scn, design=d2)
    rng = np.random.default_rng(0)
    states = [scn.x0] + [scn.x0 * s for s in rng.uniform(0.1, 0.9, size=5)]
    assert _plans(cached, states) == _plans(fresh, states)
    # the plant rebuilds the trigger sets from these tables: they must survive the cache exactly
    from controller.trigger_sets import tables_to_dict

    assert tables_to_dict(cached.trigger_tables()) == tables_to_dict(fresh.trigger_tables())


def test_a_corrupt_cache_file_is_recomputed(cache):
    scn = load_scenario("ch2-event")
    _, key, _ = design_cache.cached_design(scn)
    path = cache / f"{key}.npz"
    path.write_bytes(path.read_bytes()[:200])
    d, _, hit = design_cache.cached_design(scn)
    assert not hit and d.Zf.H.shape[0] == 84
    assert design_cache.load_design(path, key) is not None, "rewritten whole"


def test_a_tampered_array_is_not_trusted(cache):
    scn = load_scenario("ch2-event")
    d, key, _ = design_cache.cached_design(scn)
    path = cache / f"{key}.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["P"] = arrays["P"] + 1e-12
    np.savez(path, **arrays)
    assert design_cache.load_design(path, key) is None


def test_the_hash_follows_the_design_fields_and_the_versions(cache, monkeypatch):
    scn = load_scenario("ch2-event")
    key = design_cache.design_hash(scn)
    assert design_cache.design_hash(scn.replace(steps=10, seed=4)) == key, "run fields do not matter"
    assert design_cache.design_hash(scn.replace(N=6)) != key
    assert design_cache.design_hash(scn.replace(options={"rpi_max_iter": 300})) != key
    monkeypatch.setattr(design_cache, "_versions", lambda: {"numpy": "0"})
    assert design_cache.design_hash(scn) != key


def test_ncs_design_json_reports_the_design_hash(cache, capsys):
    assert main(["design", "ch2-event", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["design_hash"] == design_cache.design_hash(load_scenario("ch2-event"))
