"""The gain design's cache (agents/design_cache.py): the same bits as a computation, keyed by
everything mu_hat depends on, off with SKYTOW_NO_CACHE, and nothing but a recomputation when
its folder or a file in it is unusable."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skytow.agents import design_cache, gain
from skytow.plant.model import FlyCrane

OPTIONS = {"radius": 0.08, "samples": 40, "seed": 0}


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(design_cache.CACHE_DIR_ENV, str(tmp_path / "cache"))
    monkeypatch.delenv(design_cache.NO_CACHE_ENV, raising=False)
    design_cache.take_computed()
    return tmp_path / "cache" / design_cache.SUBFOLDER


def _same(a: gain.MuEstimate, b: gain.MuEstimate) -> bool:
    return (a.mu_hat.hex() == b.mu_hat.hex() and a.tau_at_max.hex() == b.tau_at_max.hex()
            and a.e_h_at_max.tobytes() == b.e_h_at_max.tobytes()
            and (a.radius, a.samples, a.seed, a.unconverged) == (b.radius, b.samples, b.seed, b.unconverged))


def test_a_cached_estimate_is_the_computed_one_to_the_bit_and_is_read_not_computed(model, q_ref, cache):
    direct = gain.estimate_mu(model, q_ref, **OPTIONS)
    first = design_cache.estimate_mu(model, q_ref, **OPTIONS)
    assert [item["samples"] for item in design_cache.take_computed()] == [40]
    assert len(list(cache.glob("*.json"))) == 1
    second = design_cache.estimate_mu(model, q_ref, **OPTIONS)
    assert design_cache.take_computed() == []  # read from the file
    assert _same(first, direct) and _same(second, direct)


@pytest.mark.parametrize("change", [{"radius": 0.09}, {"samples": 41}, {"seed": 1}, {"q_ref": 1e-3}, {"cable_m": 1.6},
                                    {"edge_m": 1.1}])
def test_every_input_of_mu_hat_is_in_the_key(model, q_ref, cache, change):
    design_cache.estimate_mu(model, q_ref, **OPTIONS)
    design_cache.take_computed()
    options = OPTIONS | {k: v for k, v in change.items() if k in OPTIONS}
    other_model = FlyCrane(**{k: v for k, v in change.items() if k in ("cable_m", "edge_m")})
    other_ref = q_ref + change.get("q_ref", 0.0)
    design_cache.estimate_mu(other_model, other_ref, **options)
    assert len(design_cache.take_computed()) == 1 and len(list(cache.glob("*.json"))) == 2


def test_the_load_mass_and_the_period_are_not_in_the_key(q_ref, cache):
    """Neither enters mu_hat: the period only k* = tau_o_bar(mu) / T, computed every time."""
    design_cache.estimate_mu(FlyCrane(load_mass_kg=1.0), q_ref, **OPTIONS)
    design_cache.estimate_mu(FlyCrane(load_mass_kg=3.0), q_ref, **OPTIONS)
    assert len(design_cache.take_computed()) == 1


def test_no_cache_env_neither_reads_nor_writes(model, q_ref, cache, monkeypatch):
    monkeypatch.setenv(design_cache.NO_CACHE_ENV, "1")
    assert not design_cache.enabled()
    design_cache.estimate_mu(model, q_ref, **OPTIONS)
    assert not cache.exists()
    monkeypatch.setenv(design_cache.NO_CACHE_ENV, "0")
    assert design_cache.enabled()


def test_a_corrupt_or_foreign_file_is_recomputed_and_replaced(model, q_ref, cache):
    first = design_cache.estimate_mu(model, q_ref, **OPTIONS)
    (path,) = cache.glob("*.json")
    path.write_text("{not json")
    again = design_cache.estimate_mu(model, q_ref, **OPTIONS)
    assert _same(again, first) and len(design_cache.take_computed()) == 2
    record = json.loads(path.read_text())
    record["inputs"]["samples"] = 7  # a file whose inputs are not its key's: never trusted
    record["estimate"]["mu_hat"] = 99.0
    path.write_text(json.dumps(record))
    assert design_cache.estimate_mu(model, q_ref, **OPTIONS).mu_hat == first.mu_hat


def test_an_unwritable_cache_folder_only_costs_the_computation(model, q_ref, tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv(design_cache.CACHE_DIR_ENV, str(blocker))  # a folder cannot be made under a file
    monkeypatch.delenv(design_cache.NO_CACHE_ENV, raising=False)
    design_cache.take_computed()
    estimate = design_cache.estimate_mu(model, q_ref, **OPTIONS)
    assert _same(estimate, gain.estimate_mu(model, q_ref, **OPTIONS))
    assert [item["path"] for item in design_cache.take_computed()] == [None]


def test_the_folder_is_skytow_cache_dir_else_xdg_else_home(monkeypatch, tmp_path):
    monkeypatch.setenv(design_cache.CACHE_DIR_ENV, str(tmp_path / "x"))
    assert design_cache.cache_dir() == tmp_path / "x"
    monkeypatch.delenv(design_cache.CACHE_DIR_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert design_cache.cache_dir() == tmp_path / "xdg" / "skytow"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert design_cache.cache_dir() == tmp_path / "home" / ".cache" / "skytow"
