"""The two jobs as plain functions, without Celery: they take ids, open their own sessions and are idempotent.

- :mod:`workers.jobs.mesh`: one mesh (claim -> compute -> store);
- :mod:`workers.jobs.analysis`: one analysis (claim -> load inputs -> run -> render -> store), with
  :mod:`workers.jobs.inputs` (the descriptor matrices), :mod:`workers.jobs.report` (the quality and config
  documents, the rendered report) and :mod:`workers.jobs.progress` (progress on the row and to listeners).

The embedded local pool (workers/local.py) calls them directly; the Celery tasks (workers/tasks.py) wrap them and
map :data:`workers.retry.TRANSIENT_ERRORS` to a retry.
"""
