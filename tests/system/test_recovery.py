"""Recovery with the database as the source of truth (workers/leases.py, workers/reconcile.py, ``scalescope recover``).

Fast: a claim is refused while a live worker holds the work and taken over from an expired or dead holder; the
reconciler re-sends exactly the abandoned and the lost work (and nothing a live worker holds or the broker still
has); ``scalescope recover`` prints what it sent. Slow (real Celery workers, private PostgreSQL and Redis): a whole
worker (main process and pool) SIGKILLed mid-analysis and mid-mesh and started again 10 s later, with Redis intact or
restarted empty, ends with the results of an undisturbed run; a mesh delivered twice at once is computed once.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from datetime import timedelta

import pytest
from sqlalchemy import update

from bench import faultkit
from service.config import Settings
from service.storage import leases as sql
from service.storage import repository as repo
from service.storage.db import session_scope
from service.storage.models import Analysis, Mesh, utcnow
from tests.helpers import REPO, ellipsoid_off, unique_name
from workers import leases
from workers.reconcile import _note, broker_messages, reconcile_once

pytestmark = pytest.mark.services
FOREIGN = "another-host|4026531836|1.100|7.200"  # a holder on another machine: only its lease tells


def _identity_of_finished(*, with_parent: bool) -> str:
    """The holder name of a process that has exited; ``with_parent``: its parent (a stand-in for a worker's main
    process) has exited too, i.e. a whole worker died."""
    code = "from workers.leases import identity; print(identity())"
    if with_parent:
        code = (f"import subprocess, sys; print(subprocess.run([sys.executable, '-c', {code!r}], "
                "capture_output=True, text=True, check=True).stdout.strip())")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO,
                          env={**faultkit.os.environ, "PYTHONPATH": str(REPO)})
    return done.stdout.strip()


def _meshes(settings: Settings, n: int, prefix: str = "rec") -> tuple[int, list[int]]:
    with session_scope(settings) as session:
        dataset = repo.get_or_create_dataset(session, unique_name(prefix))
        ids = [repo.add_mesh(session, dataset, ellipsoid_off(seed=9100 + i), name=f"m{i}.off", fmt="off",
                             label=f"c{i % 2}").id for i in range(n)]
        return dataset.id, ids


def _set(settings: Settings, model, row_id: int, **values) -> None:
    with session_scope(settings) as session:
        session.execute(update(model).where(model.id == row_id).values(**values))


def _retire(settings: Settings, mesh_ids=(), analysis_ids=()) -> None:
    """Leave nothing behind for the reconcilers of later tests' workers in this database to send again."""
    for model, ids in ((Mesh, mesh_ids), (Analysis, analysis_ids)):
        with session_scope(settings) as session:
            session.execute(update(model).where(model.id.in_(list(ids)))
                            .values(status="failed", worker=None, lease_expires_at=None, enqueued_at=None))


# ------------------------------------------------------------------------------------------------ holders


def test_a_holder_is_dead_only_when_it_ran_here_and_is_gone():
    me = leases.identity()
    assert not leases.holder_dead(me) and not leases.holder_dead(me, with_parent=True)
    child = _identity_of_finished(with_parent=False)
    assert leases.holder_dead(child) and not leases.holder_dead(child, with_parent=True)  # its parent: this test
    assert leases.holder_dead(_identity_of_finished(with_parent=True), with_parent=True)
    assert not leases.holder_dead(FOREIGN) and not leases.holder_dead(FOREIGN, with_parent=True)
    for junk in (None, "", "host:123", "a|b|c|d", me.replace("|", "/")):
        assert not leases.holder_dead(junk)
    # a reused process id is not the holder: same pid, another start time
    host, namespace, parent, own = me.split("|")
    assert leases.holder_dead(f"{host}|{namespace}|{parent}|{own.split('.')[0]}.1")


# ------------------------------------------------------------------------------------------------ claims


def test_a_claim_is_refused_while_a_live_worker_holds_the_work(pg_settings):
    settings = Settings(database_url=pg_settings.database_url, lease_seconds=60)
    _, (mesh_id,) = _meshes(settings, 1)
    with session_scope(settings) as session:
        assert leases.claim(session, "mesh", mesh_id, "me|1|1.1|1.1", settings)  # queued: free
        session.execute(update(Mesh).where(Mesh.id == mesh_id).values(status="computing"))
    with session_scope(settings) as session:
        assert not leases.claim(session, "mesh", mesh_id, FOREIGN, settings)  # held, lease live
        assert leases.claim(session, "mesh", mesh_id, "me|1|1.1|1.1", settings)  # the holder itself
    _set(settings, Mesh, mesh_id, worker=leases.identity())  # this live process holds it
    with session_scope(settings) as session:
        assert not leases.claim(session, "mesh", mesh_id, FOREIGN, settings)
    _set(settings, Mesh, mesh_id, worker=_identity_of_finished(with_parent=False))  # a pool process that died
    with session_scope(settings) as session:
        assert leases.claim(session, "mesh", mesh_id, FOREIGN, settings)  # taken over at once, lease still live
        assert sql.holder_of(session, "mesh", mesh_id) == ("computing", FOREIGN)
    _set(settings, Mesh, mesh_id, lease_expires_at=utcnow() - timedelta(seconds=1))
    with session_scope(settings) as session:
        assert leases.claim(session, "mesh", mesh_id, "me|1|1.1|1.1", settings)  # expired: free
        assert not sql.renew(session, "mesh", mesh_id, FOREIGN, 60)  # the old holder cannot renew it
        assert sql.renew(session, "mesh", mesh_id, "me|1|1.1|1.1", 60)
    with session_scope(settings) as session:
        repo.set_mesh_status(session, mesh_id, "done")  # finishing drops the lease
        assert sql.holder_of(session, "mesh", mesh_id) == ("done", None)


def test_an_analysis_is_claimed_once_and_never_after_it_ended(pg_settings):
    from workers.tasks import analysis_parameters, claim_analysis

    settings = Settings(database_url=pg_settings.database_url, lease_seconds=60, max_attempts=2)
    dataset_id, _ = _meshes(settings, 1)
    with session_scope(settings) as session:
        dataset = repo.require_dataset_by_id(session, dataset_id)
        aid = repo.create_analysis(session, dataset, analysis_parameters()).id
    assert claim_analysis(settings, aid, "w1|1|1.1|1.1") is None
    refused = claim_analysis(settings, aid, FOREIGN)
    assert refused == "it is running, held by the live worker w1|1|1.1|1.1"
    for status in ("done", "failed"):
        _set(settings, Analysis, aid, status=status, lease_expires_at=utcnow() - timedelta(seconds=5))
        assert claim_analysis(settings, aid, FOREIGN) == f"it is {status}"  # a stale message never re-runs it
    # a job that died on every delivery: the third claim (max_attempts = 2) fails it instead of running it again
    _set(settings, Analysis, aid, status="queued", attempts=2, worker=None, lease_expires_at=None)
    assert claim_analysis(settings, aid, FOREIGN).startswith("worker lost 2 times")
    with session_scope(settings) as session:
        analysis = session.get(Analysis, aid)
        assert (analysis.status, analysis.worker, analysis.lease_expires_at) == ("failed", None, None)


def test_a_lease_is_renewed_while_the_job_runs(pg_settings):
    settings = Settings(database_url=pg_settings.database_url, lease_seconds=3)
    _, (mesh_id,) = _meshes(settings, 1)
    holder = leases.identity()
    with session_scope(settings) as session:
        assert leases.claim(session, "mesh", mesh_id, holder, settings)
        repo.set_mesh_status(session, mesh_id, "computing")
    with leases.renewing(settings, "mesh", mesh_id, holder):
        time.sleep(4.5)  # longer than the lease: only the renewals keep it
        with session_scope(settings) as session:
            assert not leases.claim(session, "mesh", mesh_id, FOREIGN, settings)
    time.sleep(3.5)  # renewals stopped with the job: the lease runs out
    with session_scope(settings) as session:
        assert leases.claim(session, "mesh", mesh_id, FOREIGN, settings)
    _retire(settings, [mesh_id])


def test_sending_work_records_when_it_was_sent(pg_settings):
    from workers.dispatch import _mark_queued

    _, ids = _meshes(pg_settings, 2)
    before = utcnow()
    _mark_queued(ids, pg_settings)
    with session_scope(pg_settings) as session:
        rows = session.query(Mesh.enqueued_at, Mesh.status).filter(Mesh.id.in_(ids)).all()
    assert all(status == "queued" and sent is not None and sent >= before - timedelta(seconds=5)
               for sent, status in rows)


# ------------------------------------------------------------------------------------------------ the reconciler


@pytest.fixture()
def private_redis(tmp_path):
    if faultkit.shutil.which("redis-server") is None:
        pytest.skip("redis-server not installed")
    with faultkit.PrivateRedis(tmp_path / "redis", appendonly=False) as server:
        yield server


def _queue_ids(redis_server, queue: str) -> dict[str, list[int]]:
    """{kind: ids, in queue order} of the messages in the private Redis."""
    import redis

    from workers.celery_app import queue_names

    client, out = redis.Redis(port=redis_server.port), {}
    for kind in ("mesh", "analysis"):
        found = {"mesh": set(), "analysis": set()}
        ids = []
        for raw in client.lrange(queue_names(queue)[kind], 0, -1):
            found[kind].clear()
            _note(found, raw)
            ids += sorted(found[kind])
        out[kind] = ids
    return out


def test_the_reconciler_resends_abandoned_and_lost_work_only(pg_settings, private_redis, tmp_path):
    from workers.tasks import analysis_parameters

    queue = unique_name("recq")
    settings = Settings(database_url=pg_settings.database_url, broker_url=private_redis.url(), celery_queue=queue,
                        lease_seconds=60, task_time_limit=600)
    producer = faultkit.producer(private_redis.url(), queue, 600)
    dataset_id, ids = _meshes(settings, 10)
    expired, live, dead, orphan, legacy, lost, present, recent, never, done = ids
    now = utcnow()
    computing = {"status": "computing"}
    _set(settings, Mesh, expired, **computing, worker=FOREIGN, lease_expires_at=now - timedelta(seconds=2))
    _set(settings, Mesh, live, **computing, worker=FOREIGN, lease_expires_at=now + timedelta(seconds=60))
    _set(settings, Mesh, dead, **computing, worker=_identity_of_finished(with_parent=True),
         lease_expires_at=now + timedelta(seconds=60))  # a whole worker that died: no need to wait for its lease
    _set(settings, Mesh, orphan, **computing, worker=_identity_of_finished(with_parent=False),
         lease_expires_at=now + timedelta(seconds=60))  # a dead pool process: its live main process re-queues it
    _set(settings, Mesh, legacy, **computing, worker=None, lease_expires_at=None,
         updated_at=now - timedelta(hours=2))  # claimed without a lease, untouched past the visibility timeout
    for mesh_id in (lost, present):
        _set(settings, Mesh, mesh_id, enqueued_at=now - timedelta(seconds=120))
    _set(settings, Mesh, recent, enqueued_at=now - timedelta(seconds=5))  # its message may be on its way
    _set(settings, Mesh, done, status="done", enqueued_at=now - timedelta(seconds=120))
    faultkit.send_meshes(producer, queue, [present])
    with session_scope(settings) as session:
        dataset = repo.require_dataset_by_id(session, dataset_id)
        stuck, finished = (repo.create_analysis(session, dataset, analysis_parameters()).id for _ in range(2))
    _set(settings, Analysis, stuck, status="running", worker=FOREIGN, lease_expires_at=now - timedelta(seconds=1))
    _set(settings, Analysis, finished, status="done", worker=None, enqueued_at=now - timedelta(seconds=120))

    preview = reconcile_once(settings, app=producer, dry_run=True)
    mine, mine_a = set(ids), {stuck, finished}
    expect_meshes, expect_analyses = {expired, dead, legacy, lost}, {stuck}
    assert {i for i, _ in preview.resent["mesh"]} & mine == expect_meshes
    assert _queue_ids(private_redis, queue)["mesh"] == [present]  # a dry run sends nothing

    report = reconcile_once(settings, app=producer)
    assert report.broker_inspected and report.publish_errors == 0
    assert {i for i, _ in report.resent["mesh"]} & mine == expect_meshes
    assert {i for i, _ in report.resent["analysis"]} & mine_a == expect_analyses
    reasons = dict(report.resent["mesh"])
    assert "expired" in reasons[expired] and "is gone" in reasons[dead] and "no lease" in reasons[legacy]
    assert "no broker queue" in reasons[lost]
    queued = _queue_ids(private_redis, queue)
    assert sorted(set(queued["mesh"]) & mine) == sorted(expect_meshes | {present})
    assert set(queued["analysis"]) & mine_a == expect_analyses
    with session_scope(settings) as session:
        statuses = repo.mesh_statuses(session, ids)
        rows = {m.id: m for m in session.query(Mesh).filter(Mesh.id.in_(ids))}
        assert session.get(Analysis, stuck).status == "queued" and session.get(Analysis, finished).status == "done"
    assert {m: statuses[m] for m in (live, orphan)} == {live: "computing", orphan: "computing"}
    assert all(statuses[m] == "queued" and rows[m].worker is None and rows[m].enqueued_at >= now
               for m in expect_meshes)
    # the next look finds everything in the broker or held: nothing is sent twice
    again = reconcile_once(settings, app=producer)
    assert {i for i, _ in again.resent["mesh"]} & mine == set()
    assert {i for i, _ in again.resent["analysis"]} & mine_a == set()
    _retire(settings, ids, [stuck, finished])


def test_the_broker_scan_sees_queued_and_unacknowledged_messages(private_redis):
    import redis

    from workers.celery_app import queue_names

    queue = unique_name("scan")
    settings = Settings(broker_url=private_redis.url(), celery_queue=queue)
    producer = faultkit.producer(private_redis.url(), queue, 600)
    faultkit.send_meshes(producer, queue, [11, 12])
    faultkit.send_analysis(producer, queue, 21)
    client = redis.Redis(port=private_redis.port)
    # what kombu does when a worker takes a message: pop it, then record it as unacknowledged
    raw = client.rpop(queue_names(queue)["mesh"])
    client.hset("unacked", "tag-1", json.dumps([json.loads(raw), queue, queue]))
    assert broker_messages(settings) == {"mesh": {11, 12}, "analysis": {21}}
    assert broker_messages(Settings(broker_url="amqp://guest@127.0.0.1//")) is None  # not inspectable


def test_scalescope_recover_prints_what_it_sent(pg_settings, private_redis):
    queue = unique_name("cli")
    _, (mesh_id,) = _meshes(pg_settings, 1)
    _set(pg_settings, Mesh, mesh_id, status="computing", worker=FOREIGN,
         lease_expires_at=utcnow() - timedelta(seconds=3))
    env = faultkit.service_env(pg_settings.database_url, private_redis.url(), queue)

    def recover(*args: str) -> str:
        done = subprocess.run([sys.executable, "-c", "from cli import main; main()", "recover", *args], env=env,
                              capture_output=True, text=True, timeout=120, cwd=REPO)
        assert done.returncode == 0, done.stderr[-3000:]
        return done.stdout

    assert f"would send again: mesh {mesh_id}: lease of {FOREIGN} expired" in recover("--dry-run")
    out = recover()
    assert f"sent again: mesh {mesh_id}: lease of {FOREIGN} expired" in out and "job(s) sent again" in out
    assert mesh_id in _queue_ids(private_redis, queue)["mesh"]
    assert f"mesh {mesh_id}:" not in recover()  # sent once: now queued with its message in the broker
    _retire(pg_settings, [mesh_id])


def test_scalescope_recover_without_a_broker_sends_nothing(pg_settings):
    _, (mesh_id,) = _meshes(pg_settings, 1)
    _set(pg_settings, Mesh, mesh_id, status="computing")  # what an interrupted local run leaves
    env = {**faultkit.os.environ, "DATABASE_URL": pg_settings.database_url, "PYTHONPATH": str(REPO)}
    env.pop("CELERY_BROKER_URL", None)
    done = subprocess.run([sys.executable, "-c", "from cli import main; main()", "recover"], env=env,
                          capture_output=True, text=True, timeout=120, cwd=REPO)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "nothing to send again" in done.stdout and str(mesh_id) in done.stdout
    assert _status(pg_settings, mesh_id) == "computing"  # untouched
    _retire(pg_settings, [mesh_id])


def test_one_reconciler_looks_at_a_time(pg_settings):
    """While another look holds the advisory lock, a look skips its round (and changes nothing)."""
    settings = Settings(database_url=pg_settings.database_url, broker_url="redis://127.0.0.1:1/0")
    _, (mesh_id,) = _meshes(settings, 1)
    _set(settings, Mesh, mesh_id, status="computing", worker=FOREIGN,
         lease_expires_at=utcnow() - timedelta(seconds=3))
    with session_scope(settings) as holder:
        assert sql.try_reconcile_lock(holder)
        report = reconcile_once(settings, dry_run=True)
        assert report.skipped and report.total == 0
    report = reconcile_once(settings, dry_run=True)  # the lock went with the other look's transaction
    assert not report.skipped and mesh_id in {i for i, _ in report.resent["mesh"]}
    _retire(settings, [mesh_id])


# ------------------------------------------------------------------------------------------------ whole worker killed

# The task time limit makes the broker's visibility timeout 1.2 x 600 + 5 = 725 s: far beyond these tests'
# deadlines, so what brings the work back is the reconciler, never Redis' redelivery.
KILL_TIME_LIMIT = 600
RECOVERY_DEADLINE = 180  # seconds from the restart (the goal)


def _comparable(results: dict) -> dict:
    doc = json.loads(json.dumps(results))
    doc.pop("timings", None)
    return doc


class _Stack:
    """Private PostgreSQL and Redis, and how to send work the way workers/dispatch.py does (row first, then the
    message), through a producer bound to the private broker."""

    def __init__(self, servers, redis_server):
        self.settings = Settings(database_url=servers.settings.database_url, broker_url=redis_server.url(),
                                 celery_queue=servers.queue, task_time_limit=KILL_TIME_LIMIT)
        self.env = {**servers.env, "CELERY_BROKER_URL": redis_server.url()}
        self.queue, self.logs, self.redis = servers.queue, servers.logs, redis_server
        self.producer = faultkit.producer(redis_server.url(), servers.queue, KILL_TIME_LIMIT)
        self.workers: list[faultkit.Service] = []

    def worker(self, name: str) -> faultkit.Service:
        worker = faultkit.celery_worker(self.env, self.logs / f"{name}.log", concurrency=2)
        self.workers.append(worker)
        worker.wait_for_log(" ready.", timeout=90)
        return worker

    def send_meshes(self, ids: list[int]) -> None:
        with session_scope(self.settings) as session:
            sql.mark_enqueued(session, "mesh", ids)
        faultkit.send_meshes(self.producer, self.queue, ids)

    def send_analysis(self, dataset_id: int) -> int:
        from workers.tasks import analysis_parameters

        with session_scope(self.settings) as session:
            dataset = repo.require_dataset_by_id(session, dataset_id)
            aid = repo.create_analysis(session, dataset, analysis_parameters(n_random=5)).id
            sql.mark_enqueued(session, "analysis", [aid])
        faultkit.send_analysis(self.producer, self.queue, aid)
        return aid

    def add(self, files, prefix: str) -> tuple[int, list[int]]:
        with session_scope(self.settings) as session:
            dataset = repo.get_or_create_dataset(session, unique_name(prefix))
            ids = [repo.add_mesh(session, dataset, data, name=name, fmt="off", label=f"c{i % 3}").id
                   for i, (name, data) in enumerate(files)]
            return dataset.id, ids

    def finished(self, mesh_ids, analysis_ids) -> bool:
        with session_scope(self.settings) as session:
            meshes = repo.mesh_statuses(session, mesh_ids)
            analyses = [session.get(Analysis, a).status for a in analysis_ids]
        return all(s in ("done", "failed") for s in [*meshes.values(), *analyses])

    def wait(self, mesh_ids, analysis_ids, timeout: float, what: str) -> float:
        started = time.monotonic()
        try:
            faultkit.wait_until(lambda: self.finished(mesh_ids, analysis_ids), timeout, what, interval=0.25)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n" + "\n---\n".join(w.log(6000) for w in self.workers)) from None
        return time.monotonic() - started

    def mesh_result(self, mesh_id: int):
        from sqlalchemy import func, select

        from service.storage.models import Descriptor, Spectrum

        with session_scope(self.settings) as session:
            mesh = session.get(Mesh, mesh_id)
            assert (mesh.status, mesh.error, mesh.attempts, mesh.worker) == ("done", None, 0, None), mesh.error
            assert session.scalar(select(func.count()).select_from(Spectrum).where(Spectrum.mesh_id == mesh_id)) == 1
            spectrum = repo.load_spectrum(session, mesh_id)
            vectors = session.scalar(select(func.count()).select_from(Descriptor).where(Descriptor.mesh_id == mesh_id))
        return spectrum.eigenvalues, vectors

    def analysis_result(self, analysis_id: int) -> dict:
        with session_scope(self.settings) as session:
            analysis = session.get(Analysis, analysis_id)
            assert (analysis.status, analysis.worker, analysis.attempts) == ("done", None, 0), analysis.error
            return _comparable(analysis.results)


def _undisturbed_mesh(settings: Settings, file):
    """The mesh job's numerical part run here, undisturbed (workers.tasks.compute_work, no database)."""
    from service.pipeline import descriptor_grid, required_k_max
    from workers.tasks import MeshWork, compute_work

    grid = descriptor_grid(settings.k, settings.t)
    name, data = file
    outcome = compute_work(MeshWork(0, "4pi2", grid, required_k_max(grid, settings), settings, data=data, fmt="off",
                                    name=name))
    assert outcome.error is None, outcome.error
    return outcome


def _small_files(n: int, seed: int):
    axes = [(1, 1, 1), (1, 1.6, 1), (1, 1, 2.2)]
    return [(f"s{seed}-{i}.off", ellipsoid_off(axes[i % 3], seed=seed * 1000 + i)) for i in range(n)]


def _faust_file():
    from tests.helpers import shared_dataset

    path = sorted((shared_dataset("faust-5k") / "meshes").glob("*.off"))[0]
    return path.name, path.read_bytes()


@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.timeout(900)
@pytest.mark.parametrize("fault", ["worker-killed", "worker-killed-elsewhere-and-redis-emptied"])
def test_a_whole_worker_killed_mid_analysis_and_mid_mesh_recovers_by_itself(tmp_path, fault):
    """The whole worker (main process and both pool processes) is SIGKILLed while one pool process runs an
    analysis and the other computes a FAUST spectrum, and started again 10 s later; nobody runs a command.

    ``worker-killed``: the new worker's reconciler finds the dead holders on its own host at its first look.
    ``...-elsewhere-and-redis-emptied``: the holders are renamed as if they ran on another machine (so only their
    leases, default 60 s, can tell) and Redis restarts without its data meanwhile, losing the in-flight messages
    and two queued meshes; the reconciler re-sends all of it. Both end, within 3 minutes of the restart, with the
    results of the undisturbed run on the same stack."""
    from tests.helpers import private_servers

    faust = _faust_file()
    with private_servers(tmp_path, "recovery", KILL_TIME_LIMIT, SCALESCOPE_LOG_LEVEL="INFO") as servers, \
            faultkit.PrivateRedis(tmp_path / "volatile", appendonly=False) as volatile:
        stack = _Stack(servers, volatile)
        try:
            worker = stack.worker("w1")
            dataset, small = stack.add(_small_files(12, seed=1), "small")
            stack.send_meshes(small)
            stack.wait(small, [], 90, "the small meshes")
            reference_analysis = stack.send_analysis(dataset)
            stack.wait([], [reference_analysis], 120, "the undisturbed analysis")

            _, (faust_id,) = stack.add([faust], "faust")
            _, queued = stack.add(_small_files(2, seed=2), "queued")
            analysis_id = stack.send_analysis(dataset)
            stack.send_meshes([faust_id, *queued])

            def both_in_flight():
                with session_scope(stack.settings) as session:
                    running = session.get(Analysis, analysis_id).status == "running"
                    return running and repo.mesh_statuses(session, [faust_id])[faust_id] == "computing"

            faultkit.wait_until(both_in_flight, 60, "the analysis running and the FAUST mesh computing",
                                interval=0.02)
            worker.kill()
            killed_at = time.monotonic()
            if fault != "worker-killed":
                with session_scope(stack.settings) as session:
                    for model in (Mesh, Analysis):
                        session.execute(update(model).where(model.worker.is_not(None)).values(worker=FOREIGN))
                volatile.restart(crash=True)  # without its data: every message is gone
            time.sleep(max(0.0, 10 - (time.monotonic() - killed_at)))
            with session_scope(stack.settings) as session:  # still abandoned: nobody ran a command
                assert session.get(Analysis, analysis_id).status == "running"
                assert repo.mesh_statuses(session, [faust_id])[faust_id] == "computing"
            stack.worker("w2")
            restarted = time.monotonic()
            recovery = stack.wait([faust_id, *queued], [analysis_id], RECOVERY_DEADLINE, "recovery")
            print(f"\n{fault}: everything finished {recovery:.1f} s after the restart "
                  f"({time.monotonic() - killed_at:.1f} s after the kill)")
            assert restarted - killed_at >= 10

            assert stack.analysis_result(analysis_id) == stack.analysis_result(reference_analysis)
            eigenvalues, n_vectors = stack.mesh_result(faust_id)
            reference = _undisturbed_mesh(stack.settings, faust)  # the same bytes in another dataset would be copied
            assert (eigenvalues == reference.computation.spectrum.eigenvalues).all()
            assert n_vectors == len(reference.descriptors)
            for mesh_id in queued:
                stack.mesh_result(mesh_id)
            resent = [line for line in stack.workers[-1].log(400_000).splitlines() if "reconciler re-sent" in line]
            assert resent, "the work came back some other way"
            print("\n".join(line[:600] for line in resent))
        finally:
            for w in stack.workers:
                w.stop()


# ------------------------------------------------------------------------------------------------ duplicates


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_mesh_delivered_twice_at_once_is_computed_once(celery_env, start_worker, tmp_path):
    """Two messages of one mesh reach the two pool processes of a worker together (a re-send while the first
    still runs): the second finds the live lease and backs off; one computation, one spectrum."""
    from sqlalchemy import func, select

    from service.storage.models import Spectrum

    settings = celery_env.settings
    with session_scope(settings) as session:
        dataset = repo.get_or_create_dataset(session, unique_name("twice"))
        mesh_id = repo.add_mesh(session, dataset, ellipsoid_off(subdivisions=4, seed=77), name="big.off",
                                fmt="off", label="a").id  # 2,562 vertices: a second or more of solving
    worker = start_worker(concurrency=2)
    from workers.celery_app import app

    for _ in range(2):
        app.send_task("scalescope.compute_mesh", args=(mesh_id,), kwargs={"hks_c": "4pi2", "K": None, "T": None},
                      queue=celery_env.queue)
    faultkit.wait_until(lambda: _status(settings, mesh_id) in ("done", "failed"), 240, "the mesh", interval=0.25)
    assert _status(settings, mesh_id) == "done"
    log = worker.log_path.read_text(errors="replace")
    assert log.count(f"mesh {mesh_id} is held by a live worker: this delivery backs off") == 1, log[-5000:]
    assert log.count(f"mesh {mesh_id} done in") == 1, log[-5000:]
    with session_scope(settings) as session:
        assert session.scalar(select(func.count()).select_from(Spectrum).where(Spectrum.mesh_id == mesh_id)) == 1
        mesh = session.get(Mesh, mesh_id)
        assert (mesh.attempts, mesh.worker, mesh.lease_expires_at) == (0, None, None)


def _status(settings: Settings, mesh_id: int) -> str:
    with session_scope(settings) as session:
        return repo.mesh_statuses(session, [mesh_id])[mesh_id]


# ------------------------------------------------------------------------------------------------ kombu's window


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_message_lost_between_kombus_pop_and_its_unacked_record_is_sent_again(tmp_path):
    """The root cause of the block-redelivery hang, made deterministic: a worker is SIGKILLed after kombu popped a mesh
    message and before it recorded it as unacknowledged (tests/slow_ack_worker.py holds that window open). The
    message is then in no queue and not in ``unacked``: no visibility timeout can bring it back, and before the
    reconciler the mesh stayed ``queued`` until someone ran ``scalescope compute``. A worker started afterwards
    finds the queued mesh missing from the broker one lease after it was sent, and sends it again."""
    from tests.helpers import private_servers

    with private_servers(tmp_path, "window", KILL_TIME_LIMIT, SCALESCOPE_LOG_LEVEL="INFO",
                         SCALESCOPE_LEASE_SECONDS="5") as servers:
        stack = _Stack(servers, servers.redis)
        slow = faultkit.Service(
            [sys.executable, "-m", "celery", "-A", "tests.slow_ack_worker", "worker", "--pool", "prefork", "-c", "1",
             "-Q", faultkit.all_queues(stack.queue), "--loglevel", "INFO", "--without-gossip", "--without-mingle",
             "--without-heartbeat", "-n", f"slow{time.time_ns()}@%h"],
            stack.logs / "slow.log", {**stack.env, "SCALESCOPE_TEST_APPEND_DELAY": "60",
                                      "SCALESCOPE_RECONCILE_SECONDS": "0"})
        stack.workers.append(slow)
        try:
            slow.wait_for_log(" ready.", timeout=90)
            _, (mesh_id,) = stack.add(_small_files(1, seed=3), "window")
            stack.send_meshes([mesh_id])
            slow.wait_for_log("popped, not yet recorded", timeout=60)
            slow.kill()
            assert broker_messages(stack.settings) == {"mesh": set(), "analysis": set()}  # in no queue, not unacked
            assert _status(stack.settings, mesh_id) == "queued"
            stack.worker("healthy")
            took = stack.wait([mesh_id], [], 120, "the lost mesh")
            print(f"\nthe lost message was sent again and computed {took:.1f} s after the new worker was ready")
            stack.mesh_result(mesh_id)
            assert f"mesh {mesh_id}: queued, its message is in no broker queue" in stack.workers[-1].log(100_000)
        finally:
            for w in stack.workers:
                w.stop()
