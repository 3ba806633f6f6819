"""`whyte-trainer serve`: retrain when days close (or overnight) and publish snapshots.

The process keeps its zenoh session responsive: callbacks only enqueue, and
each fit runs in a worker process started with the *spawn* method (never fork
after a session exists). Every published snapshot is kept on disk; the latest
is republished at start-up and answered to queries on the model key, so a
query peer joining late gets it at once (the router keeps a copy too).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import queue
import socket
import sys
import threading
import time
from collections.abc import Collection
from datetime import datetime
from pathlib import Path

import zenoh

from whyte.core import keys
from whyte.core.bus import encoding, open_service_session, open_session, zenoh_config
from whyte.core.processes import Backoff, peak_rss_bytes, supervisor_restarts
from whyte.core.settings import ConfigError, Settings, load_for
from whyte.core.signing import SignatureError, Signer, Verifier
from whyte.query import snapshot
from whyte.trainer.day_source import DaySource, SourceError
from whyte.trainer.jobs import Job, Outcome, run
from whyte.trainer.settings import fit_options

NAME = "whyte-trainer"


def log(message: str) -> None:
    print(f"{NAME}: {message}", file=sys.stderr, flush=True)


class ArchiveError(ConfigError):
    """A version that would rewrite an archived snapshot."""


class SnapshotArchive:
    """Every published snapshot of one area: ``<dir>/<area>/v000001.whyte``, written atomically,
    with its signature beside it (``v000001.whyte.sig``, the zenoh attachment it was put with).

    Only snapshots whose signature verifies are taken back at start: a file
    planted in the archive is skipped, and said so. Versions never go back and
    an archived snapshot is never rewritten: the next version is above every
    archived one, whatever key signed it (a retired key's snapshots stop
    verifying, but their versions were published), and `save` refuses a
    version already on disk.
    """

    def __init__(
        self,
        directory: Path,
        area: str,
        key_expr: str = "",
        signer: Signer | None = None,
        verifier: Verifier | None = None,
    ) -> None:
        self.directory = Path(directory) / keys.check_segment(area, "area")
        self.directory.mkdir(parents=True, exist_ok=True)
        self.key_expr = key_expr
        self.signer = signer or Signer(None, "trainer")
        self.verifier = verifier or Verifier(None, "trainer", required=False)

    @classmethod
    def from_settings(cls, settings: Settings) -> SnapshotArchive:
        site, area = settings.site, settings.trainer.area
        return cls(
            Path(settings.trainer.snapshot_dir),
            area,
            keys.model(site.id, area),
            Signer.for_site(site, "trainer"),
            Verifier.for_site(site, "trainer"),
        )

    def attachment(self, data: bytes) -> bytes | None:
        """The signature to put `data` with (Ed25519 is deterministic: the same each time)."""
        return self.signer.attachment(self.key_expr, data)

    def versions(self) -> list[int]:
        found = []
        for path in self.directory.glob("v*.whyte"):
            try:
                found.append(int(path.stem[1:]))
            except ValueError:
                continue
        return sorted(found)

    def next_version(self) -> int:
        """One above every archived version (verified or not): what the next fit publishes."""
        return max(self.versions(), default=0) + 1

    def save(self, version: int, data: bytes) -> Path:
        """Archive `data` as `version`; ArchiveError if that version is archived already."""
        path = self.directory / f"v{version:06d}.whyte"
        temporary = path.with_suffix(".tmp")
        with open(temporary, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        try:
            os.link(temporary, path)  # unlike a rename, never replaces what is there
        except FileExistsError:
            raise ArchiveError(
                f"{path} is archived already: snapshots are never rewritten"
            ) from None
        finally:
            temporary.unlink()
        signature = self.attachment(data)
        if signature is not None:
            sig_path = path.with_name(path.name + ".sig")
            sig_path.with_suffix(".tmp").write_bytes(signature)
            os.replace(sig_path.with_suffix(".tmp"), sig_path)
        return path

    def latest(self) -> tuple[int, bytes] | None:
        """The newest snapshot that loads and whose signature verifies (others are skipped,
        and said so)."""
        for version in reversed(self.versions()):
            path = self.directory / f"v{version:06d}.whyte"
            data = path.read_bytes()
            sig_path = path.with_name(path.name + ".sig")
            signature = sig_path.read_bytes() if sig_path.exists() else None
            try:
                self.verifier.check(self.key_expr, data, signature)
                snapshot.loads(data)
            except SignatureError as exc:
                log(f"skipping snapshot v{version}: signature: {exc}")
                continue
            except snapshot.SnapshotError as exc:
                log(f"skipping corrupt snapshot v{version}: {exc}")
                continue
            return version, data
        return None


def plan(
    source: DaySource, days: int, handled: Collection[str] = ()
) -> tuple[list[str], str | None]:
    """Which days to train on and which to hold out, or ([], None) if no closed day is new."""
    return plan_days(source.closed_days(), days, handled)


def plan_days(
    closed: list[str], days: int, handled: Collection[str] = ()
) -> tuple[list[str], str | None]:
    """The latest `days` closed days but the newest, held out; ([], None) when every closed
    day was `handled` already. A day that closed late (older than the newest) is new too."""
    if not closed or set(closed) <= set(handled):
        return [], None
    if len(closed) == 1:
        return closed, None
    return closed[-(days + 1) : -1], closed[-1]


class Trainer:
    """Decides when to retrain, runs fits in a worker, publishes and archives snapshots."""

    def __init__(self, settings: Settings, source: DaySource, archive: SnapshotArchive) -> None:
        self.settings = settings
        self.source = source
        self.archive = archive
        self.requests: queue.Queue[str] = queue.Queue()
        self.latest = archive.latest()
        self.latest_trained_through = _trained_through(self.latest)  # decoded once per version
        self.latest_train_days = _train_days(self.latest)
        self.handled_through: str | None = None  # the newest closed day considered
        self.handled: set[str] = set()  # every closed day considered (a late one is new)
        self.pending: FitRun | None = None
        self.pending_closed: list[str] = []  # the closed days when the running fit started
        self.counters = {"fits": 0, "published": 0, "not_published": 0, "failed": 0}
        self.history: list[dict] = []
        self._lock = threading.Lock()
        self._last_hour_run: str | None = None
        self.status_key: str | None = None  # keys.status(site, "trainer", ident), set by serve
        self.waiting = ""  # what the trainer waits for (the store), shown in status

    # -- requests ---------------------------------------------------------------
    def on_day_closed(self, sample: zenoh.Sample) -> None:
        self.requests.put(str(sample.key_expr).split("/")[-2])

    def due_by_clock(self, now: float) -> bool:
        hour = self.settings.trainer.retrain_hour
        if hour < 0:
            return False
        local = datetime.fromtimestamp(now, self.settings.site.zone)
        stamp = local.strftime("%Y-%m-%d")
        if local.hour == hour and self._last_hour_run != stamp:
            self._last_hour_run = stamp
            return True
        return False

    # -- fitting ----------------------------------------------------------------
    def maybe_start(self) -> bool:
        """Start a fit if one is wanted and none is running; True if one started.

        A retrain that would learn nothing new is skipped, and the reason logged.
        """
        if self.pending is not None:
            return False
        closed = self.source.closed_days()
        train, holdout = plan_days(closed, self.settings.trainer.days, self.handled)
        if not train:
            since = f" since {self.handled_through}" if self.handled_through else " yet"
            log(f"not retraining: no newly closed day{since}")
            return False
        skip = self._nothing_new(closed, train, holdout)
        if skip:
            with self._lock:
                self._handle(closed)
            log(f"not retraining: {skip}")
            return False
        newest = max(self.handled, default="")
        late = sorted(day for day in set(closed) - self.handled if day < newest)
        job = build_job(
            self.settings, self.source, train, holdout, self.latest, self.archive.next_version()
        )
        log(
            f"fitting v{job.version} on {len(train)} day(s) {train[0]}..{train[-1]}"
            + (f", holding out {holdout}" if holdout else "")
            + (f" (closed late: {', '.join(late)})" if late else "")
        )
        fit_run = FitRun(job)
        with self._lock:
            self.pending, self.pending_closed = fit_run, closed
        return True

    def _nothing_new(self, closed: list[str], train: list[str], holdout: str | None) -> str:
        """Why a fit on `train` would learn nothing new ("" when it would)."""
        version = self.latest[0] if self.latest else None
        newest = holdout or train[-1]  # a fit that passes is refitted with its holdout day
        if self.latest_train_days is not None:  # e.g. a restart
            trained = {*train, newest} <= self.latest_train_days
        else:  # a snapshot from before train_days were recorded: its last day decides
            trained = newest == self.latest_trained_through
        if trained:
            return f"v{version} already trained through {newest}"
        new = set(closed) - self.handled
        if self.handled and not new & {*train, holdout}:
            return (
                f"{', '.join(sorted(new))} closed late but are older than the "
                f"{len(train)} training days (trainer.days)"
            )
        return ""

    def _handle(self, closed: list[str]) -> None:
        """The days of `closed` were considered (call with the lock held)."""
        self.handled.update(closed)
        self.handled_through = closed[-1] if closed else self.handled_through

    def collect(self, publisher: zenoh.Publisher) -> Outcome | None:
        """Handle a finished fit: archive and publish it when it qualifies.

        Status replies see the fit as running until it is published (or
        refused) and recorded: whoever waits for "handled, not fitting" (the
        demo's summary) then finds the last publication in the history.
        """
        fit_run = self.pending
        if fit_run is None or not fit_run.done():
            return None
        try:
            outcome: Outcome | None = fit_run.result()
        except Exception as exc:  # a failed fit must not stop the trainer
            log(f"fit failed: {type(exc).__name__}: {exc}")
            outcome = None
        entry = None if outcome is None else self._record(outcome, publisher)
        with self._lock:
            if entry is None:
                self.counters["failed"] += 1
            else:
                self.counters["fits"] += 1
                self.counters["published" if entry["published"] else "not_published"] += 1
                self.history.append(entry)
            self._handle(self.pending_closed)
            self.pending = None
        return outcome

    def _record(self, outcome: Outcome, publisher: zenoh.Publisher) -> dict:
        """Archive and publish a qualifying snapshot, log the decision; the history entry."""
        entry = {"published": outcome.publish, "reason": outcome.reason, **outcome.metrics}
        if not (outcome.publish and outcome.snapshot is not None):
            entry["published"] = False
            kept = f"v{self.latest[0]} stays" if self.latest else "nothing published yet"
            log(f"not published ({kept}): {outcome.reason}")
            return entry
        model = outcome.model  # the snapshot reproduces it exactly (checked in the job)
        version = snapshot.snapshot_version(outcome.snapshot)
        self.archive.save(version, outcome.snapshot)
        with self._lock:
            self.latest = (version, outcome.snapshot)
            self.latest_trained_through = outcome.metrics["train_days"][-1]
            self.latest_train_days = set(outcome.metrics["train_days"])
        publisher.put(outcome.snapshot, attachment=self.archive.attachment(outcome.snapshot))
        entry.update(
            version=version,
            periods_s=[float(p) for p in model.periods_],
            clusters=model.n_clusters,
            bytes=len(outcome.snapshot),
        )
        log(
            f"published v{version}: periods {_hours(model.periods_)}, "
            f"{model.n_clusters} clusters, {len(outcome.snapshot)} B ({outcome.reason})"
        )
        return entry

    # -- queryables -------------------------------------------------------------
    def answer_latest(self, query: zenoh.Query) -> None:
        with self._lock:
            latest = self.latest
        if latest is not None:
            query.reply(
                self.archive.key_expr or query.key_expr,
                latest[1],
                encoding=encoding(snapshot.SNAPSHOT_SCHEMA),
                attachment=self.archive.attachment(latest[1]),
            )

    def status(self) -> dict:
        with self._lock:  # one consistent view: a fit and its record change together
            version = self.latest[0] if self.latest else None
            state = {
                "fitting": self.pending is not None,
                "handled_through": self.handled_through,
                "trained_through": self.latest_trained_through,
                "waiting_for": self.waiting or None,
                **self.counters,
                "history": self.history[-50:],
            }
        saved = self.archive.directory / f"v{version:06d}.whyte" if version else None
        return {
            "process": "trainer",
            "ident": self.status_key.rsplit("/", 1)[-1] if self.status_key else None,
            "latest_version": version,
            "latest_at": saved.stat().st_mtime if saved and saved.exists() else None,
            **state,
            "peak_rss": peak_rss_bytes(),
            "restarts": supervisor_restarts(),
        }

    def answer_status(self, query: zenoh.Query) -> None:
        try:  # reply on our own key: the query may be a wildcard (whyte-query status)
            query.reply(
                self.status_key or query.key_expr,
                json.dumps(self.status()).encode(),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        except Exception as exc:  # callbacks must not raise into zenoh
            log(f"status query error: {exc!r}")


def _hours(periods_s) -> str:
    return ", ".join(f"{p / 3600:.1f} h" for p in periods_s) or "none"


def _exit_with_parent(parent: int) -> None:
    """A fit worker whose trainer died (even by SIGKILL) stops instead of running on."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _train_days(latest: tuple[int, bytes] | None) -> set[str] | None:
    """The days a published snapshot trained on; None if it does not say (older snapshots)."""
    days = snapshot.loads(latest[1]).metadata.get("train_days") if latest else None
    return {str(day) for day in days} if isinstance(days, list) else None


def _trained_through(latest: tuple[int, bytes] | None) -> str | None:
    """The last day a published snapshot trained on."""
    return snapshot.loads(latest[1]).metadata.get("trained_through") if latest else None


class FitRun:
    """One fit in its own process, started with spawn (never fork once a session exists).

    A process per fit (not a pool) can be terminated when the trainer stops
    mid-fit, and returns its memory when done. It is not daemonic so that the
    structure selection can start its own (spawned) workers; it ends with
    its parent all the same (`_exit_with_parent`).
    """

    _context = multiprocessing.get_context("spawn")

    def __init__(self, job: Job) -> None:
        self._results, sender = self._context.Pipe(duplex=False)
        self._process = self._context.Process(
            target=_fit_in_worker, args=(job, sender), daemon=False, name="whyte-fit"
        )
        self._process.start()
        sender.close()

    def done(self) -> bool:
        return self._results.poll() or not self._process.is_alive()

    def result(self) -> Outcome:
        try:
            kind, value = self._results.recv()
        except EOFError:
            self._process.join(5)
            raise RuntimeError(f"fit worker died (exit code {self._process.exitcode})") from None
        finally:
            self._results.close()
        self._process.join(5)
        if kind == "error":
            raise RuntimeError(value)
        return value

    def stop(self) -> None:
        if self._process.is_alive():
            self._process.terminate()
        self._process.join(5)


def _fit_in_worker(job: Job, sender) -> None:
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    try:
        sender.send(("ok", run(job)))
    except Exception as exc:  # reported to the trainer, which logs and carries on
        sender.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        sender.close()


def serve(settings: Settings, source: DaySource | None, stop: threading.Event, ident: str) -> int:
    """Serve until `stop`; `source` None reads the shards over this process's session."""
    site, area = settings.site.id, settings.trainer.area
    archive = SnapshotArchive.from_settings(settings)
    session = open_service_session(settings.bus, stop, log)
    if session is None:  # stopped while waiting for the router
        return 0
    with session:
        trainer = Trainer(settings, source or _source(settings, session), archive)
        trainer.status_key = keys.status(site, "trainer", ident)
        publisher = session.declare_publisher(
            keys.model(site, area),
            encoding=encoding(snapshot.SNAPSHOT_SCHEMA),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        entities = [
            session.declare_queryable(keys.model(site, area), trainer.answer_latest, complete=True),
            session.declare_queryable(keys.status(site, "trainer", ident), trainer.answer_status),
        ]
        if settings.trainer.on_day_closed:
            entities.append(
                session.declare_subscriber(keys.all_days_closed(site), trainer.on_day_closed)
            )
        republish_latest(trainer.latest, archive, publisher)
        log(f"serving site {site} area {area}")
        try:
            _loop(trainer, publisher, stop)
        finally:
            if trainer.pending is not None:
                log("stopping: the running fit is abandoned")
                trainer.pending.stop()
            for entity in entities:
                entity.undeclare()
            publisher.undeclare()
    return 0


def republish_latest(
    latest: tuple[int, bytes] | None, archive: SnapshotArchive, publisher: zenoh.Publisher
) -> None:
    """Put the newest archived snapshot again, unless a newer one exists that no longer
    verifies (its key retired): peers hold that one, and an older one would roll them back."""
    newest = archive.next_version() - 1
    if latest is None:
        return
    if latest[0] < newest:
        log(
            f"not republishing v{latest[0]}: v{newest} is archived but does not verify; "
            f"the next fit publishes v{newest + 1}"
        )
        return
    publisher.put(latest[1], attachment=archive.attachment(latest[1]))
    log(f"republished v{latest[0]} from {archive.directory}")


def _loop(trainer: Trainer, publisher: zenoh.Publisher, stop: threading.Event) -> None:
    wanted = True  # days may have closed while the trainer was not running
    store_wait, retry_at = Backoff(), 0.0
    while not stop.is_set():
        try:
            day = trainer.requests.get(timeout=0.1)
            log(f"day {day} closed")
            wanted = True
        except queue.Empty:
            pass
        wanted = wanted or trainer.due_by_clock(time.time())
        trainer.collect(publisher)
        if wanted and trainer.pending is None and time.monotonic() >= retry_at:
            try:  # the store may still be starting or recovering: wait for it, never exit
                trainer.maybe_start()
            except SourceError as exc:
                delay = store_wait.next_delay()
                trainer.waiting = f"the store: {exc}"
                log(f"waiting for {trainer.waiting}; next try in {delay:g} s")
                retry_at = time.monotonic() + delay
                continue
            trainer.waiting = ""
            store_wait.reset()
            wanted = False


# -- command line (the arguments are declared in trainer.cli) ----------------------------


def _source(settings: Settings, session: zenoh.Session | None) -> DaySource:
    from whyte.trainer.day_source import BusSource, LocalSource

    site = settings.site
    if settings.trainer.source == "local":
        return LocalSource(Path(settings.store.data_dir), site.id, site.zone.key)
    assert session is not None  # trainer.source is "bus" (the settings allow no other)
    return BusSource(session, site.id)


def run_serve(args) -> int:
    from whyte.core.bus import stop_event_on_signals

    settings = load_for(args)
    stop = stop_event_on_signals()
    ident = f"{socket.gethostname()}-{os.getpid()}"
    if settings.trainer.source == "local":
        return serve(settings, _source(settings, None), stop, ident)
    # the bus source shares the serving session: opened inside serve()
    return serve(settings, None, stop, ident)


def run_once(args) -> int:
    settings = load_for(args)
    site, area = settings.site.id, settings.trainer.area
    archive = SnapshotArchive.from_settings(settings)
    needs_bus = args.publish or settings.trainer.source == "bus"
    bus = open_session(zenoh_config(settings.bus)) if needs_bus else contextlib.nullcontext()
    with bus as session:
        source = _source(settings, session)
        train, holdout = plan(source, settings.trainer.days)
        if not train:
            raise ConfigError("no closed days to train on")
        print(
            f"training on {len(train)} day(s) {train[0]}..{train[-1]}"
            + (f", holding out {holdout}" if holdout else ""),
            file=sys.stderr,
            flush=True,
        )
        job = build_job(settings, source, train, holdout, archive.latest(), archive.next_version())
        outcome = run(job, progress=lambda line: print(f"  {line}", file=sys.stderr, flush=True))
        if args.out and outcome.snapshot is not None:
            Path(args.out).write_bytes(outcome.snapshot)
        if args.publish and outcome.publish:
            archive.save(job.version, outcome.snapshot)
            session.put(
                keys.model(site, area),
                outcome.snapshot,
                encoding=encoding(snapshot.SNAPSHOT_SCHEMA),
                congestion_control=zenoh.CongestionControl.BLOCK,
                attachment=archive.attachment(outcome.snapshot),
            )
    print(
        json.dumps(
            {
                "version": job.version,
                "published": bool(args.publish and outcome.publish),
                "reason": outcome.reason,
                **outcome.metrics,
            }
        )
    )
    return 0


def build_job(
    settings: Settings,
    source: DaySource,
    train: list[str],
    holdout: str | None,
    latest: tuple[int, bytes] | None,
    version: int,
) -> Job:
    """The retraining job for these days, to beat the latest published snapshot, published
    as `version` (above every archived one)."""
    return Job(
        train=[source.read(day) for day in train],
        holdout=source.read(holdout) if holdout else None,
        bounds=settings.site.bounds,
        closed_hours=settings.site.closed,
        tz=settings.site.zone.key,
        options=fit_options(settings.model),
        version=version,
        current=latest[1] if latest else None,
        policy=settings.trainer.publish_if,
        tolerance=settings.trainer.tolerance,
        site=settings.site.id,
        area=settings.trainer.area,
    )
