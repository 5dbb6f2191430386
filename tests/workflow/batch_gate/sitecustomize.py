"""Test hook: hold a run's later batches until the test opens a gate (tests/workflow/test_workflow.py).

Python imports ``sitecustomize`` at start-up from the first folder on ``sys.path`` that has one;
the kill-and-resume and worker-loss tests put this folder on ``PYTHONPATH`` for the run's
processes (the CLI process and every Dask worker it or the test starts) together with
``SHERA_TEST_GATE=<folder>`` and ``SHERA_TEST_GATE_RUN=<k>``.  Then the first k batches to start
(whichever the scheduler picks; each claims a ticket file, atomically across processes) compute at
once, and every later one waits for the file ``<folder>/open`` (or 300 s) before it computes: k
batches complete and the others cannot, so the test's kill lands in the middle of the run by
construction, whatever the machine's speed.  Without SHERA_TEST_GATE this file does nothing.
"""

import os

_GATE = os.environ.get("SHERA_TEST_GATE")
if _GATE:
    import functools
    import time

    from shera_dask.workflow import batch as _batch
    from shera_dask.workflow import job as _job

    _RUN = int(os.environ.get("SHERA_TEST_GATE_RUN", "0"))
    _original = _batch.process_batch

    def _ticket() -> bool:
        for i in range(_RUN):
            try:
                os.close(os.open(os.path.join(_GATE, f"ticket{i}"), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                return True
            except FileExistsError:
                continue
        return False

    @functools.wraps(_original)
    def process_batch(bounds, *args, **kwargs):
        if not _ticket():
            deadline = time.monotonic() + 300.0
            while not os.path.exists(os.path.join(_GATE, "open")) and time.monotonic() < deadline:
                time.sleep(0.05)
        return _original(bounds, *args, **kwargs)

    # the run submits job's reference; a worker resolves the pickled task by its module, batch
    _batch.process_batch = process_batch
    _job.process_batch = process_batch
