"""The engine's blocks on real Celery workers (workers/blocks.py): the same numbers as in-process, a block stored
once however often it is delivered, a real error failing the analysis at once, and (slow) a worker SIGKILLed in
the middle of a block costing only that block's redelivery."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from sqlalchemy import func, select

from service.analysis.engine import LocalRunner, Problem, pooled_scale_map
from service.analysis.suite import run_suite
from service.errors import AnalysisError
from service.storage.db import session_scope
from service.storage.models import AnalysisBlock
from tests.golden_analysis import synthetic_collection
from tests.unit.test_analysis_data import make_collection

pytestmark = pytest.mark.services


@pytest.fixture()
def runner_for(celery_env):
    """CeleryRunner(celery_env.settings, **options), closed when the test ends (its heartbeat thread stopped)."""
    from workers.blocks import CeleryRunner

    made = []

    def make(**options):
        made.append(CeleryRunner(celery_env.settings, **options))
        return made[-1]

    yield make
    for runner in made:
        runner.close()


def _doc(suite) -> dict:
    doc = json.loads(json.dumps(suite.doc))
    doc.pop("timings")
    return doc


def _rows(settings, run: str) -> list[tuple[int, int]]:
    with session_scope(settings) as session:
        return session.execute(select(AnalysisBlock.round, AnalysisBlock.block)
                               .where(AnalysisBlock.run == run).order_by(AnalysisBlock.round, AnalysisBlock.block)
                               ).all()


def test_blocks_on_workers_equal_the_in_process_suite(celery_env, start_worker, runner_for):
    from workers.blocks import worker_counts

    coll = make_collection(n_classes=6, per_class=10, T=6, seed=7, noise=0.8)
    options = {"T": 6, "n_random": 4, "n_shapley": 8, "block_rows": 8}
    local = run_suite(coll, **options)
    start_worker(concurrency=2)
    runner = runner_for(help=False)
    seen = []
    remote = run_suite(coll, runner=runner, progress=lambda stage, fraction: seen.append((stage, fraction)), **options)
    assert _doc(remote) == _doc(local)  # bit-identical: the same block function, another process
    for key, vec in local.per_query.items():
        np.testing.assert_array_equal(remote.per_query[key], vec)
    counts = worker_counts(celery_env.settings, runner.run_id)
    assert "caller" not in runner.computed_by and sum(counts.values()) == len(_rows(celery_env.settings,
                                                                                    runner.run_id)) - 1
    assert len(counts) == 2  # both worker processes took blocks
    fractions = [f for s, f in seen if s.startswith("blocks")]
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(0.9) and len(set(fractions)) > 3


@pytest.mark.timeout(120)  # a misrouted block would leave the round waiting
def test_a_worker_on_the_blocks_queue_alone_computes_the_blocks(celery_env, start_worker, runner_for):
    """Block tasks travel on ``<base>.blocks``: a worker dedicated to that queue (``--queues blocks``) completes a
    round that nobody else helps with."""
    from workers.blocks import worker_counts
    from workers.celery_app import queue_names

    coll = make_collection(n_classes=4, per_class=6, T=6, seed=3)
    problem = Problem({"WKS": coll.get("WKS", T=6)}, {"WKS": pooled_scale_map(12)}, coll.codes)
    tasks = [{"descriptor": "WKS", "rows": list(range(s, s + 6)), "variants": [{"name": "full", "full": 1}]}
             for s in range(0, 24, 6)]
    start_worker(concurrency=1, queues=queue_names(celery_env.queue)["blocks"])
    runner = runner_for(help=False, stall_seconds=600)
    blocks = runner.run(problem, tasks, "test")
    assert len(list(blocks)) == 4 and sum(worker_counts(celery_env.settings, runner.run_id).values()) == 4


def test_a_block_delivered_twice_is_stored_and_counted_once(celery_env, start_worker, runner_for):
    from workers.blocks import analysis_block_task, run_block

    coll = make_collection(n_classes=4, per_class=6, T=6, seed=2)
    X = coll.get("WKS", T=6)
    problem = Problem({"WKS": X}, {"WKS": pooled_scale_map(12)}, coll.codes)
    tasks = [{"descriptor": "WKS", "rows": list(range(s, s + 6)), "variants": [{"name": "full", "full": 1}]}
             for s in range(0, 24, 6)]
    runner = runner_for(help=True)  # no worker yet: the caller computes every block
    first = runner.run(problem, tasks, "test")
    assert runner.computed_by == {"caller": 4}
    # The same block delivered again, in this process and through a real worker: nothing new is stored.
    assert run_block(celery_env.settings, None, runner.run_id, 1, 2, tasks[2]) == "duplicate"
    start_worker(concurrency=1)
    analysis_block_task.apply_async(args=(None, runner.run_id, 1, 2, tasks[2]))
    analysis_block_task.apply_async(args=(None, runner.run_id, 1, 2, tasks[2]))
    time.sleep(3)
    assert _rows(celery_env.settings, runner.run_id) == [(0, 0), (1, 0), (1, 1), (1, 2), (1, 3)]
    ap = np.concatenate([r["ap"]["full"] for r in first])
    from service.retrieval import evaluate

    np.testing.assert_array_equal(ap, evaluate(X, coll.labels).ap)


def test_a_real_error_in_a_block_fails_the_round_at_once(celery_env, start_worker, runner_for):
    coll = make_collection(n_classes=4, per_class=6, T=6, seed=2)
    problem = Problem({"WKS": coll.get("WKS", T=6)}, {"WKS": pooled_scale_map(12)}, coll.codes)
    tasks = [{"descriptor": "WKS", "rows": list(range(24)), "variants": [{"name": "bad", "bogus": 1}]}]
    start_worker(concurrency=1)
    started = time.monotonic()
    with pytest.raises(AnalysisError, match=r"query block 0 of round 1 \(test\) failed: unknown variant"):
        runner_for(help=False).run(problem, tasks, "test")
    assert time.monotonic() - started < 30  # at once, not at a timeout


def test_block_messages_lost_by_the_broker_are_sent_again(celery_env, start_worker, runner_for):
    """Two block messages vanish from the queue before any worker reads them (what a worker SIGKILLed between
    kombu's BRPOP and its unacked record leaves: the message is in neither place, and no redelivery comes). A
    caller that does not help sends exactly those again once the round stalls; the suite ends with the
    in-process numbers and every block stored once."""
    import base64

    import redis

    from tests.helpers import REDIS_HOST, REDIS_PORT
    from workers.celery_app import queue_names

    coll = make_collection(n_classes=6, per_class=10, T=6, seed=7, noise=0.8)
    options = {"T": 6, "n_random": 4, "n_shapley": 8, "block_rows": 8}
    local = run_suite(coll, **options)
    runner = runner_for(help=False, stall_seconds=10)
    client = redis.Redis(host=REDIS_HOST, port=REDIS_PORT, db=celery_env.redis_db)
    lost: list[int] = []

    def progress(stage: str, fraction: float) -> None:
        if lost or not stage.startswith("blocks"):
            return
        for _ in range(2):  # no worker runs yet: the round's messages are all still queued
            message = json.loads(client.rpop(queue_names(celery_env.queue)["blocks"]))
            lost.append(json.loads(base64.b64decode(message["body"]))[0][3])  # args: (analysis, run, round, block)
        start_worker(concurrency=1)

    remote = run_suite(coll, runner=runner, progress=progress, **options)
    assert len(lost) == 2
    assert runner.resent == [(1, b) for b in sorted(lost)]  # only the lost ones, only once
    assert _doc(remote) == _doc(local)
    rows = _rows(celery_env.settings, runner.run_id)
    assert len(rows) == len(set(rows)) and {b for r, b in rows if r == 1} >= set(lost)


@pytest.mark.slow
def test_a_worker_sigkilled_mid_block_costs_only_that_block(celery_env, start_worker, runner_for):
    """Worker A is SIGKILLed (with its pool child) while it computes a block; its message is redelivered after
    the visibility timeout to worker B; the caller does not help, so the redelivery alone completes the round (or,
    when the kill fell between kombu's pop and its unacked record, the caller's re-send after the stall).
    The results equal the undisturbed in-process run and every block is stored exactly once."""
    from workers.blocks import worker_counts

    coll = synthetic_collection(1500, 20, seed=15)
    coll = type(coll)(coll.names, coll.labels, {"MINE": coll.get("WKS", 100, 16)}, order=coll.order)
    options = {"descriptors": ["MINE"], "n_random": 10, "n_shapley": 20, "block_rows": 128}
    reference = run_suite(coll, runner=LocalRunner(1), **options)
    a = start_worker(concurrency=1)
    b = start_worker(concurrency=1)
    runner = runner_for(help=False)
    killed = {}

    def progress(stage: str, fraction: float) -> None:
        if killed or not stage.startswith("blocks"):
            return
        counts = worker_counts(celery_env.settings, runner.run_id)
        if sum(counts.values()) >= 2:  # A has stored a block and is on its next one
            a.kill()
            killed["at"] = time.monotonic()
            killed["stored_before"] = sum(counts.values())

    result = run_suite(coll, runner=runner, progress=progress, **options)
    assert killed, "the worker was never killed: the test proved nothing"
    assert _doc(result) == _doc(reference)
    rows = _rows(celery_env.settings, runner.run_id)
    assert len(rows) == len(set(rows))  # unique by construction; and every block is there exactly once
    with session_scope(celery_env.settings) as session:
        per_round = dict(session.execute(select(AnalysisBlock.round, func.count()).where(
            AnalysisBlock.run == runner.run_id).group_by(AnalysisBlock.round)).all())
    assert per_round[0] == 1 and set(per_round) == {0, 1, 2}
    assert b.proc.poll() is None and a.proc.poll() is not None


def test_the_analysis_task_delivered_twice_runs_once(celery_env, tmp_path):
    """Two deliveries of one analysis at once (what a Redis sweep by another consumer causes): the second sees the
    first's live heartbeat and waits; the analysis ends done, with the numbers of the in-process suite."""
    from dataclasses import replace

    from bench.faultkit import wait_until
    from service.analysis import Collection
    from service.storage import repository as repo
    from service.storage.models import Analysis
    from tests.helpers import WorkerProcess, unique_name
    from workers.celery_app import app
    from workers.tasks import analysis_parameters

    coll = make_collection(n_classes=6, per_class=10, T=6, seed=4, noise=0.8)
    X = coll.get("WKS", T=6)
    settings = celery_env.settings
    with session_scope(settings) as session:
        dataset = repo.get_or_create_dataset(session, unique_name("twice"))
        repo.import_descriptor_set(session, dataset, "MINE", np.array(coll.names), coll.labels, X)
        aid = repo.create_analysis(session, dataset, analysis_parameters(descriptors=["MINE"], n_random=3)).id
    env = replace(celery_env, env={**celery_env.env, "SCALESCOPE_DISTRIBUTED_MIN_SHAPES": "0"})
    worker = WorkerProcess(env, tmp_path / "w.log", concurrency=2)
    try:
        worker.wait_ready()
        for _ in range(2):
            app.send_task("scalescope.run_analysis", args=(aid,), queue=celery_env.queue)

        def ended():
            with session_scope(settings) as session:
                a = session.get(Analysis, aid)
                return (a.status, a.error, a.results) if a.status in ("done", "failed") else None

        status, error, results = wait_until(ended, 180, "the analysis", interval=0.5)
        assert status == "done", error + "\n" + worker.log()
        time.sleep(2 * 5)  # a second caller, had it started, would now be writing blocks
        with session_scope(settings) as session:
            assert session.scalar(select(func.count()).select_from(AnalysisBlock)
                                  .where(AnalysisBlock.analysis_id == aid)) == 0
            assert session.get(Analysis, aid).status == "done"
    finally:
        worker.stop()
    ref = run_suite(Collection(coll.names, coll.labels, {"MINE": X}), descriptors=["MINE"], n_random=3).doc
    for key in ("retrieval", "saliency", "interactions", "shapley", "robustness"):
        assert json.loads(json.dumps(results[key])) == json.loads(json.dumps(ref[key])), key
