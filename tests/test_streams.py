"""The random streams: one key per draw, every sentinel distinct and above every variant index."""

import numpy as np

from shera_dask import streams


def test_every_stream_id_is_distinct_and_no_variant_reaches_them():
    ids = dict(streams.STREAMS)
    reserved = {f"NOISE_STAMP_STREAM+{k}": streams.NOISE_STAMP_STREAM + k
                for k in range(1, streams.NOISE_STAMP_STREAMS)}
    every = list(ids.values()) + list(reserved.values())
    assert len(set(every)) == len(every), "two random streams share an id"
    # the largest variant index a run can have (shears x rotations of any sane run) stays below them
    assert streams.variant_index(10 ** 6, 999, 1000) < min(every)
    # every sentinel of the module is in STREAMS (a new one must be registered to be checked)
    named = {k: v for k, v in vars(streams).items() if k.endswith("_STREAM")}
    assert named == ids


def test_rng_for_is_the_seed_sequence_of_its_key():
    got = streams.rng_for(3, 12345, streams.METACAL_NOISE_STREAM, 7).standard_normal(4)
    ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence(
        (3, 12345, 2 ** 31 + 20, 7)))).standard_normal(4)
    assert np.array_equal(got, ref)
    # metacal's fixnoise fields and the PSF models' positions no longer draw the same numbers
    assert not np.array_equal(streams.rng_for(3, 1, streams.METACAL_NOISE_STREAM, 0).standard_normal(2),
                              streams.rng_for(3, 1, streams.POSITION_STREAM, 0).standard_normal(2))
