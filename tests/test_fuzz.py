"""Property-based fuzzing of every loader (hypothesis): random bytes and mutations of valid
files must give a one-line InputError or a valid object, never another exception.

A bounded, derandomized budget here (the same examples every run); ``python
benchmarks/fuzz.py`` runs the same targets for as long as asked.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from fuzz_targets import mutate, run_one, targets

BUDGET = settings(derandomize=True, max_examples=30, deadline=None, database=None,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
OPS = st.lists(st.tuples(st.integers(0, 6), st.integers(0, 2**20), st.integers(0, 2**16)), min_size=1, max_size=8)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    w = tmp_path_factory.mktemp("fuzz")
    return w, {t.name: t for t in targets(w)}


NAMES = ["case.json", "camera.json", "mesh.ply", "mesh.obj", "mesh.stl", "points.ply", "mask.png", "depth.npy",
         "pipeline.toml", "training.toml", "intrinsics.json", "intrinsics.yml", "label.png", "CAM_K.yml",
         "camPose.yml", "rgbd depth .npy", "rgbd depth .png"]


def test_every_target_is_fuzzed(work):
    assert sorted(work[1]) == sorted(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_the_valid_seeds_load(work, name):
    """The seeds are valid files, accepted unchanged (so mutants start from valid input)."""
    w, ts = work
    assert [run_one(ts[name], seed, w) for seed in ts[name].seeds] == [False] * len(ts[name].seeds)


@pytest.mark.parametrize("name", NAMES)
def test_mutated_valid_files(work, name):
    w, ts = work
    t = ts[name]

    @BUDGET
    @given(st.sampled_from(range(len(t.seeds))), OPS)
    def prop(k, ops):
        run_one(t, mutate(t.seeds[k], ops), w)

    prop()


@pytest.mark.parametrize("name", NAMES)
def test_random_bytes(work, name):
    w, ts = work

    @settings(BUDGET, max_examples=15)
    @given(st.binary(max_size=2048))
    def prop(data):
        run_one(ts[name], data, w)

    prop()
