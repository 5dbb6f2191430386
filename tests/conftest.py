"""Shared test set-up.  Its presence puts tests/ on sys.path, so that test files in sub-folders
(tests/measurement/) import the helpers here: ``from extras import require`` (a missing test extra
fails in CI instead of skipping), ``analytic``, ``galsim_truth``."""
