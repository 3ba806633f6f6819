"""``whyte-query costmap``: the nav2 mask published live as a ROS 2 OccupancyGrid.

Every ``--period`` the latest model snapshot (held by a `QueryPeer` on the same
session, or read from ``--snapshot FILE``) is turned into the mask of
``whyte.ros.nav2`` over ``[now, now + --for)`` (hours nobody watched unknown,
or ``--unobserved COST``, never free) and put, as ``nav_msgs/msg/OccupancyGrid`` CDR, on the
rmw_zenoh key of ``--topic`` (``<domain>/<topic>/nav_msgs::msg::dds_::OccupancyGrid_/
<Jazzy type hash>``) with rmw_zenoh's attachment (sequence number, source
timestamp, GID). The process declares the liveliness tokens a ROS 2 node and
its publisher declare (``NN`` and ``MP``, QoS reliable + transient local, depth
1), and keeps the last grid in an advanced-publisher cache so a subscriber that
joins late (costmap filters subscribe transient-local) gets it at once.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
import time
from dataclasses import dataclass
from typing import Any

import zenoh
import zenoh.ext

from whyte.core.bus import open_session, stop_event_on_signals, zenoh_config
from whyte.core.settings import ConfigError, load_for
from whyte.core.signing import Verifier
from whyte.core.timeparse import parse_duration
from whyte.query import questions
from whyte.query.floor import VersionFloor
from whyte.query.peer import QueryPeer
from whyte.query.snapshot import SnapshotError
from whyte.ros import nav2, rmw

# reliability default (reliable), durability 1 = TRANSIENT_LOCAL, history keep-last depth 1
COSTMAP_QOS = ":1:,1:,:,:,,"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--topic", default="/whyte/people_mask", help="ROS topic of the grid")
    p.add_argument("--domain", type=int, default=0, help="ROS domain id (default 0)")
    p.add_argument("--frame", default="map", help="frame_id of the grid (default map)")
    p.add_argument("--period", default="1h", help="how often the grid is refreshed (default 1h)")
    p.add_argument(
        "--for", dest="span", default="1h", help="interval the cost covers from now (default 1h)"
    )
    p.add_argument("--cell", type=float, help="cell size, metres (default query.cell_m)")
    p.add_argument("--node", default="whyte_costmap", help="ROS node name in the tokens")
    p.add_argument(
        "--count", type=int, default=0, help="stop after N grids (default 0: until a signal)"
    )
    p.add_argument(
        "--snapshot",
        metavar="FILE",
        help="publish the masks of this snapshot file instead of the site's latest model",
    )
    nav2.add_unobserved_argument(p)
    p.set_defaults(snapshot_ok=True)


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (ConfigError, ValueError, zenoh.ZError) as exc:
        print(f"whyte-query costmap: error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    flags = {"site.id": getattr(args, "site", None), "query.area": getattr(args, "area", None)}
    settings = load_for(args, flags)
    site, area = settings.site.id, settings.query.area
    period, span = parse_duration(args.period), parse_duration(args.span)
    if not (period > 0 and span > 0):
        raise ValueError("--period and --for must be positive durations")
    cell = float(args.cell if args.cell is not None else settings.query.cell_m)
    if not (math.isfinite(cell) and cell > 0):
        raise ValueError(f"--cell must be a positive number of metres, got {cell:g}")
    grid = Grid(span, cell, settings.site.bounds, nav2.parse_unobserved(args.unobserved))
    key = rmw.topic_key(args.domain, args.topic, nav2.OCCUPANCY_GRID, nav2.OCCUPANCY_GRID_HASH)
    stop = stop_event_on_signals()
    conf = zenoh_config(settings.bus, connect=getattr(args, "connect", None))
    trust = Verifier.for_site(settings.site, "trainer")  # the keys of --config, not of the env
    floor = VersionFloor.for_site(settings.site, "query")
    with (
        open_session(conf) as session,
        _model_peer(args, session, site, area, trust, floor) as peer,
    ):
        zid = str(session.info.zid())
        names = [
            rmw.liveliness_token(args.domain, zid, 0, "NN", args.node),
            rmw.liveliness_token(
                args.domain,
                zid,
                1,
                "MP",
                args.node,
                topic=(args.topic, nav2.OCCUPANCY_GRID, nav2.OCCUPANCY_GRID_HASH),
                qos=COSTMAP_QOS,
            ),
        ]
        tokens = [session.liveliness().declare_token(n) for n in names]
        gid = hashlib.sha256(names[1].encode()).digest()[:16]
        publisher = zenoh.ext.declare_advanced_publisher(
            session,
            key,
            encoding=zenoh.Encoding("application/cdr"),
            congestion_control=zenoh.CongestionControl.BLOCK,
            cache=zenoh.ext.CacheConfig(max_samples=1),
            sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=1.0),
        )
        log(f"publishing {args.topic} on {key} every {args.period}")
        try:
            _publish(args, peer, publisher, gid, grid, period, stop)
        finally:
            publisher.undeclare()
            for token in tokens:
                token.undeclare()
    return 0


def _model_peer(
    args: argparse.Namespace,
    session: zenoh.Session,
    site: str,
    area: str,
    trust: Verifier,
    floor: VersionFloor,
) -> QueryPeer:
    """The model: the site's latest on the bus (signatures checked), or a snapshot file
    (`--snapshot`: the operator's own, read as `whyte-query --snapshot` reads it)."""
    if args.snapshot:
        try:
            return QueryPeer.from_file(args.snapshot)
        except OSError as exc:
            why = exc.strerror or exc
            raise ValueError(f"cannot read snapshot {args.snapshot}: {why}") from None
        except SnapshotError as exc:
            raise ValueError(f"unusable snapshot {args.snapshot}: {exc}") from None
    return QueryPeer(session, site, area, trust=trust, floor=floor)


@dataclass(frozen=True)
class Grid:
    """What every published mask covers: [now, now + span_s), cells, the unwatched value."""

    span_s: float
    cell_m: float
    site_bounds: tuple[float, float, float, float]
    fill: int


def _publish(args, peer: QueryPeer, publisher, gid: bytes, grid: Grid, period, stop) -> None:
    """Put a mask every `period` until `stop` (or `--count` masks); warnings said on change."""
    sent, said = 0, None
    while not stop.is_set() and (args.count <= 0 or sent < args.count):
        if peer.held is None:
            stop.wait(0.2)  # no model yet
            continue
        now = time.time()
        mask, warning = _mask(peer.model, now, grid)
        if warning != said:  # once per change, not every period
            log(warning or "the interval is observed again: predicted costs")
            said = warning
        sent += 1
        att = rmw.Attachment(sent, time.time_ns(), gid)
        publisher.put(
            nav2.occupancy_grid_cdr(mask, now, args.frame), attachment=rmw.encode_attachment(att)
        )
        log(
            f"grid {sent}: {mask.width} x {mask.height} cells of {grid.cell_m:g} m, "
            f"model v{peer.version}, {mask.summary()}"
        )
        if args.count <= 0 or sent < args.count:
            stop.wait(period)


def _mask(model: Any, now: float, grid: Grid) -> tuple[nav2.Mask, str | None]:
    bounds = questions.model_bounds(model, grid.site_bounds)
    end = now + grid.span_s
    xe, ye, counts = questions.presence_counts(model, now, end, grid.cell_m, bounds)
    exposure = questions.exposure_of(model, now, end)
    return nav2.covered_mask(nav2.mask_from_counts(counts, xe, ye), exposure, grid.fill)


def log(message: str) -> None:
    print(f"whyte-query costmap: {message}", file=sys.stderr, flush=True)
