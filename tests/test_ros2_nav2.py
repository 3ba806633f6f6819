"""nav2 outputs: the PGM/YAML mask as map_server loads it, the OccupancyGrid CDR, the hash."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from whyte.query import snapshot
from whyte.query.cli import main
from whyte.query.model import WhyteModel
from whyte.ros import nav2, rmw

DAY_S = 86_400.0
T = 1_780_000_000.0
T0 = 1_780_272_000.0  # 2026-06-01 00:00 UTC, a Monday
CORNER = (9.75, 5.75)  # inside the top-right cell of a 0.5 m grid over [0, 10] x [0, 6]


def corner_model() -> WhyteModel:
    """People only around CORNER, every hour of the day alike (a flat time kernel)."""
    return WhyteModel(
        [DAY_S],
        [[*CORNER, 0.0, 0.0]],
        [np.diag([0.2**2, 0.2**2, 100.0, 100.0])],
        [0.3],
        cell_m=0.5,
        bin_s=600.0,
        metadata={"tz": "UTC", "bounds": [0.0, 10.0, 0.0, 6.0]},
    )


def load_like_map_server(yaml_path):
    """nav2_map_server's loadMapYaml + loadMapFromFile (map_io.cpp), for 8-bit grey PGMs."""
    meta = {}
    for line in yaml_path.read_text().splitlines():
        key, _, value = line.partition(":")
        meta[key.strip()] = value.strip()
    for required in ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"):
        assert required in meta, required
    raw = (yaml_path.parent / meta["image"]).read_bytes()
    fields, pos = [], 0
    while len(fields) < 4:  # magic, width, height, maxval; '#' comments skipped
        while raw[pos : pos + 1].isspace():
            pos += 1
        if raw[pos : pos + 1] == b"#":
            pos = raw.index(b"\n", pos)
            continue
        end = pos
        while not raw[end : end + 1].isspace():
            end += 1
        fields.append(raw[pos:end].decode())
        pos = end
    assert fields[0] == "P5" and fields[3] == "255"
    width, height = int(fields[1]), int(fields[2])
    pixels = np.frombuffer(raw[pos + 1 :], np.uint8).reshape(height, width)
    shade = pixels / 255.0
    negate = int(meta["negate"])
    assert meta["mode"] == "raw"
    occ_percent = np.round(shade * 255)  # raw mode: the pixel value is the cell value
    cell = np.where((occ_percent >= 0) & (occ_percent <= 100), occ_percent, -1).astype(np.int8)
    data = np.empty(width * height, np.int8)
    for y in range(height):  # msg.data[width * (height - y - 1) + x] = cell(x, y)
        data[width * (height - y - 1) : width * (height - y)] = cell[y]
    origin = [float(v) for v in meta["origin"].strip("[]").split(",")]
    return data.reshape(height, width), float(meta["resolution"]), origin, negate, pixels


def test_nav2_mask_lights_the_corner_at_its_world_position(tmp_path, capsys):
    snap = tmp_path / "corner.snap"
    snap.write_bytes(snapshot.dumps(corner_model(), 3, trainer="test"))
    prefix = tmp_path / "masks" / "people"
    prefix.parent.mkdir()
    argv = ["--snapshot", str(snap), "map", "--at", "2026-05-28T09:00Z", "--for", "1h"]
    code = main([*argv, "--cell", "0.5", "--format", "nav2", "--out", str(prefix), "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    result = json.loads(out.out)
    data, resolution, origin, negate, pixels = load_like_map_server(prefix.with_suffix(".yaml"))
    assert (resolution, origin, negate) == (0.5, [0.0, 0.0, 0.0], 0)
    assert data.shape == (12, 20) and (result["width"], result["height"]) == (20, 12)
    # the image's top-right pixel is the corner; everything far from it is 0
    assert pixels[0, -1] == pixels.max() > 50
    assert pixels[-1, 0] == 0 and pixels[6:, :10].max() == 0
    # the loaded grid: row j = y index from the origin; the peak cell's centre is CORNER
    j, i = np.unravel_index(np.argmax(data), data.shape)
    centre = (origin[0] + (i + 0.5) * resolution, origin[1] + (j + 0.5) * resolution)
    assert centre == CORNER
    # cost = P(at least one detection in the cell during the hour), percent
    counts = corner_model().grid_counts(np.arange(21) * 0.5, np.arange(13) * 0.5, [T, T + 3600])[0]
    assert data[j, i] == round(100 * (1 - np.exp(-counts[i, j])))


def test_nav2_format_needs_out(tmp_path, capsys):
    snap = tmp_path / "corner.snap"
    snap.write_bytes(snapshot.dumps(corner_model(), 3, trainer="test"))
    code = main(["--snapshot", str(snap), "map", "--at", "2026-05-28T09:00Z", "--format", "nav2"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "--out PREFIX" in err and len(err.splitlines()) == 1


def test_occupancy_grid_cdr_is_what_rosbags_reads_and_writes():
    store = get_typestore(Stores.ROS2_JAZZY)
    rng = np.random.default_rng(3)
    for frame in ("map", "m", "site1/map", ""):
        cost = rng.integers(0, 101, (7, 5)).astype(np.uint8)
        mask = nav2.Mask(cost, -3.25, 1.5, 0.25)
        raw = nav2.occupancy_grid_cdr(mask, T + 0.125, frame)
        msg = store.deserialize_cdr(raw, nav2.OCCUPANCY_GRID)
        assert store.serialize_cdr(msg, nav2.OCCUPANCY_GRID) == raw
        assert (msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec) == (
            frame,
            int(T),
            125_000_000,
        )
        info = msg.info
        assert (info.width, info.height, info.resolution) == (7, 5, 0.25)
        assert (info.origin.position.x, info.origin.position.y, info.origin.orientation.w) == (
            -3.25,
            1.5,
            1.0,
        )
        assert np.array_equal(msg.data.reshape(5, 7), cost.T)  # data[i + width * j]


def test_type_hash_constant_is_the_rep2016_hash():
    store = get_typestore(Stores.ROS2_JAZZY)
    # the computation reproduces the hash rmw_zenoh's docs/design.md shows for std_msgs/String
    assert store.hash_rihs01("std_msgs/msg/String") == (
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    )
    assert store.hash_rihs01(nav2.OCCUPANCY_GRID) == nav2.OCCUPANCY_GRID_HASH


def test_rmw_zenoh_keys_and_attachment():
    assert rmw.topic_key(0, "/people", "people_msgs/msg/People") == (
        "0/people/people_msgs::msg::dds_::People_/*"
    )
    assert rmw.topic_key(3, "/ns/map/", nav2.OCCUPANCY_GRID, "RIHS01_x") == (
        "3/ns/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_x"
    )
    assert rmw.ros_type("nav_msgs::msg::dds_::OccupancyGrid_") == nav2.OCCUPANCY_GRID
    token = rmw.liveliness_token(
        0, "a1b2", 7, "MP", "whyte", topic=("/people_mask", nav2.OCCUPANCY_GRID, "RIHS01_x")
    )
    assert token == (
        "@ros2_lv/0/a1b2/0/7/MP/%/%/whyte/%people_mask/nav_msgs::msg::dds_::OccupancyGrid_/"
        "RIHS01_x/::,:,:,:,,"
    )
    import zenoh.ext

    att = rmw.Attachment(12, 1_780_000_000_123_456_789, bytes(range(16)))
    theirs = zenoh.ext.z_serialize(
        (
            "sequence_number",
            zenoh.ext.Int64(12),
            "source_timestamp",
            zenoh.ext.Int64(att.source_timestamp),
            "source_gid",
            att.source_gid,
        )
    ).to_bytes()
    assert rmw.encode_attachment(att) == theirs
    assert rmw.decode_attachment(theirs) == att
    for bad in (theirs[:-1], theirs + b"\0", b"", theirs.replace(b"source_gid", b"source_gix")):
        with pytest.raises(rmw.AttachmentError):
            rmw.decode_attachment(bad)
    for topic in ("", "/", "a//b", "a/*"):
        with pytest.raises(ValueError):
            rmw.topic_segment(topic)


@pytest.mark.bus
def test_costmap_published_live_as_occupancy_grid(tmp_path):
    import subprocess
    import sys

    import zenoh
    import zenoh.ext
    from query_helpers import (
        ENV,
        KEYS,
        REPO,
        client_config,
        finish,
        free_port,
        start_publisher,
        start_router,
        stop,
        wait_port,
        wait_until,
    )

    from whyte.core import keys
    from whyte.core.signing import ensure_key

    ensure_key(KEYS, "rossite", "trainer")  # the model is signed as rossite's trainer
    snap = tmp_path / "corner.snap"
    snap.write_bytes(snapshot.dumps(corner_model(), 3, trainer="test"))
    port = free_port()
    router = start_router(port, "--no-models")
    grids, tokens = [], []
    try:
        wait_port(port)
        model_source = start_publisher(
            port, keys.model("rossite", "main"), [], serve=snap, subscribers=0
        )
        assert model_source.stdout.readline().strip() == "published 0"
        with zenoh.open(client_config(port)) as session:
            sub = session.declare_subscriber(
                "0/whyte/mask/*/*",
                lambda s: grids.append(
                    (str(s.key_expr), s.payload.to_bytes(), s.attachment.to_bytes())
                ),
            )
            watcher = session.liveliness().declare_subscriber(
                "@ros2_lv/0/**", lambda s: tokens.append(str(s.key_expr)), history=True
            )
            costmap = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "whyte.query",
                    "--connect",
                    f"tcp/127.0.0.1:{port}",
                    "--site",
                    "rossite",
                    "costmap",
                    "--topic",
                    "/whyte/mask",
                    "--period",
                    "1s",
                    "--count",
                    "2",
                    "--cell",
                    "0.5",
                ],
                cwd=REPO,
                env=ENV,
                stderr=subprocess.PIPE,
                text=True,
            )
            late = []
            try:
                wait_until(lambda: len(grids) >= 1, 30, "the first grid")
                # a subscriber joining after it (transient local) gets grid 1 from the cache
                history = zenoh.ext.declare_advanced_subscriber(
                    session,
                    "0/whyte/mask/*/*",
                    lambda s: late.append(rmw.decode_attachment(s.attachment.to_bytes())),
                    history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
                )
                wait_until(lambda: late, 10, "the cached grid")
                history.undeclare()
                code, err = costmap.wait(60), costmap.stderr.read()
                wait_until(lambda: len(grids) >= 2, 10, f"two grids: {code} {err}")
            finally:
                if costmap.poll() is None:
                    costmap.kill()
                    costmap.wait()
                costmap.stderr.close()
            sub.undeclare()
            watcher.undeclare()
        assert finish(model_source)[0] == 0
    finally:
        stop(router)
    assert code == 0, err
    assert late[0].sequence_number == 1  # published before that subscriber existed
    store = get_typestore(Stores.ROS2_JAZZY)
    want_key = f"0/whyte/mask/nav_msgs::msg::dds_::OccupancyGrid_/{nav2.OCCUPANCY_GRID_HASH}"
    for n, (key, payload, attachment) in enumerate(grids[:2], start=1):
        assert key == want_key
        assert rmw.decode_attachment(attachment).sequence_number == n
        msg = store.deserialize_cdr(payload, nav2.OCCUPANCY_GRID)
        assert (msg.info.width, msg.info.height, msg.header.frame_id) == (20, 12, "map")
        grid = msg.data.reshape(12, 20)
        assert grid[11, 19] == grid.max() > 50 and grid[:6, :10].max() == 0  # the corner
    assert any("/MP/%/%/whyte_costmap/%whyte%mask/" in t for t in tokens), tokens
    assert any("/NN/%/%/whyte_costmap" in t for t in tokens), tokens


# -- hours nobody watched: unknown, or the operator's conservative cost, never free ----------
def watched_model(observed: list[tuple[float, float]]) -> WhyteModel:
    """The corner model with the coverage a trainer records of `observed` spans."""
    from whyte.trainer.jobs import coverage_metadata

    spans = np.array(observed, dtype=float)
    meta = coverage_metadata(spans[:, 0], spans, "UTC", "", "rossite", "main")
    model = corner_model()
    return WhyteModel(
        model.periods_,
        model.means_,
        model.covariances_,
        model.alphas_,
        cell_m=model.cell_m,
        bin_s=model.bin_s,
        metadata={**model.metadata, **meta},
    )


WEEK_09_18 = [(T0 + d * DAY_S + 9 * 3600, T0 + d * DAY_S + 18 * 3600) for d in range(7)]


@pytest.mark.parametrize(
    ("at", "flags", "cells", "unknown"),
    [
        ("2026-06-04T03:00Z", [], {255}, True),  # never watched: unknown (map_server: -1)
        ("2026-06-04T03:00Z", ["--unobserved", "60"], {60}, True),  # the declared cost
        ("2026-06-04T10:00Z", [], None, False),  # watched: the prediction
    ],
)
def test_a_nav2_mask_for_hours_nobody_watched_is_unknown_not_free(
    tmp_path, capsys, at, flags, cells, unknown
):
    snap = tmp_path / "watched.snap"
    snap.write_bytes(snapshot.dumps(watched_model(WEEK_09_18), 4))
    prefix = tmp_path / "people"
    argv = ["--snapshot", str(snap), "map", "--at", at, "--cell", "0.5", *flags]
    code = main([*argv, "--format", "nav2", "--out", str(prefix), "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    result = json.loads(out.out)
    data, *_, pixels = load_like_map_server(prefix.with_suffix(".yaml"))
    if cells is None:
        assert result["warning"] is None and result["unknown_cells"] == 0
        assert pixels[0, -1] == pixels.max() > 50  # the corner, as predicted
        assert result["coverage"]["observed"] == 1.0
        return
    assert set(np.unique(pixels)) == cells and result["coverage"]["unobserved"] == 1.0
    assert "never observed" in result["warning"] and "not free" in result["warning"]
    assert (result["unknown_cells"] == data.size) == (cells == {255})
    if cells == {255}:
        assert (data == -1).all() and result["max_cost"] is None
    code = main([*argv, "--format", "nav2", "--out", str(prefix)])  # text: the warning first
    text = capsys.readouterr().out.splitlines()
    assert text[0].startswith("WARNING: 100% of this interval") and "wrote " in text[1]


def test_unobserved_accepts_unknown_or_a_cost(tmp_path, capsys):
    assert nav2.parse_unobserved("Unknown") == nav2.UNKNOWN and nav2.parse_unobserved("0") == 0
    for bad in ("101", "-1", "free"):
        with pytest.raises(ValueError, match=r"--unobserved expects 'unknown' or a cost 0\.\.100"):
            nav2.parse_unobserved(bad)
    snap = tmp_path / "watched.snap"
    snap.write_bytes(snapshot.dumps(watched_model(WEEK_09_18), 4))
    argv = ["--snapshot", str(snap), "map", "--at", "2026-06-04T03:00Z", "--format", "nav2"]
    assert main([*argv, "--out", str(tmp_path / "m"), "--unobserved", "free"]) == 2
    assert "--unobserved expects" in capsys.readouterr().err


def test_a_partly_watched_interval_keeps_its_prediction_with_a_warning():
    from whyte.query.coverage import Exposure

    mask = nav2.Mask(np.array([[0, 40]], np.uint8), 0.0, 0.0, 0.5)
    kept, warning = nav2.covered_mask(mask, Exposure(0.75, 0.0, 0.25), nav2.UNKNOWN)
    assert kept is mask and warning.startswith("WARNING: 25% of this interval")
    assert nav2.covered_mask(mask, None, nav2.UNKNOWN)[1].startswith("note: this snapshot")
    assert nav2.covered_mask(mask, Exposure(0.5, 0.5, 0.0), 60) == (mask, None)


def test_costmap_from_a_snapshot_file_publishes_unknown_for_hours_nobody_watched(tmp_path):
    import subprocess
    import sys
    import time

    import zenoh
    from query_helpers import (
        ENV,
        REPO,
        client_config,
        free_port,
        start_router,
        stop,
        wait_port,
        wait_until,
    )

    now = time.time()  # the costmap covers [now, now + 1h): watched every day but then
    snap = tmp_path / "watched.snap"
    days = [(now + 3 * 3600 + d * DAY_S, now + 23 * 3600 + d * DAY_S) for d in range(-7, 0)]
    snap.write_bytes(snapshot.dumps(watched_model(days), 5))
    port = free_port()
    router = start_router(port, "--no-models")
    grids = []
    try:
        wait_port(port)
        with zenoh.open(client_config(port)) as session:
            sub = session.declare_subscriber(
                "0/whyte/mask/*/*", lambda s: grids.append(s.payload.to_bytes())
            )
            query = [sys.executable, "-m", "whyte.query", "--connect", f"tcp/127.0.0.1:{port}"]
            costmap = ["costmap", "--snapshot", str(snap), "--topic", "/whyte/mask", "--count", "1"]
            done = subprocess.run(
                [*query, *costmap, "--cell", "0.5"],
                cwd=REPO,
                env=ENV,
                capture_output=True,
                text=True,
                timeout=60,
            )
            wait_until(lambda: grids, 10, f"the grid: {done.stderr}")
            sub.undeclare()
    finally:
        stop(router)
    assert done.returncode == 0, done.stderr
    assert "of this interval falls in hours the model never observed" in done.stderr
    assert "every cell is unknown (-1), not free" in done.stderr
    assert "model v5, every cell unknown" in done.stderr
    msg = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(grids[0], nav2.OCCUPANCY_GRID)
    assert (msg.info.width, msg.info.height) == (20, 12) and (msg.data == -1).all()
