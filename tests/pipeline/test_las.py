"""LAS/LAZ product: a merged PLY read back from the LAS/LAZ file as it went in (coordinates to
half a millimetre, colours and attributes exactly), with its CRS, whatever the chunking, and
never as a partial file."""

from __future__ import annotations

import laspy
import numpy as np
import pyproj
import pytest

from pipeline.io.las import LasWriter, las_layout, ply_to_las, read_las, read_las_point_count
from pipeline.io.ply import PlyCloud, write_ply

UTM = np.array([500000.0, 5000000.0, 300.0])


def _cloud(n: int, seed: int = 0, shift=(0.0, 0.0, 0.0), colors: bool = True,
           max_view: int = 40) -> PlyCloud:
    rng = np.random.default_rng(seed)
    points = rng.uniform([-50, -30, 0], [450, 270, 60], (n, 3)) + np.asarray(shift)
    attributes = {"c_geo": rng.random(n).astype(np.float32),
                  "num_consistent": rng.integers(2, 12, n).astype(np.int32),
                  "view": rng.integers(0, max_view + 1, n).astype(np.int32)}
    return PlyCloud(points=points,
                    colors=rng.integers(0, 256, (n, 3), dtype=np.uint8) if colors else None,
                    normals=rng.normal(size=(n, 3)).astype(np.float32), attributes=attributes)


def _convert(tmp_path, cloud: PlyCloud, name: str = "merged.laz", **kwargs):
    write_ply(tmp_path / "merged.ply", cloud)
    count = ply_to_las(tmp_path / "merged.ply", tmp_path / name, **kwargs)
    return count, read_las(tmp_path / name)


@pytest.mark.parametrize("name", ["merged.laz", "merged.las"])
def test_round_trip_keeps_points_colours_and_attributes(tmp_path, name):
    cloud = _cloud(3000)
    count, back = _convert(tmp_path, cloud, name)
    assert count == 3000
    np.testing.assert_allclose(back["points"], cloud.points, rtol=0, atol=0.0005 + 1e-9)
    np.testing.assert_array_equal(back["colors"], cloud.colors)
    np.testing.assert_array_equal(back["extra"]["c_geo"], cloud.attributes["c_geo"])
    np.testing.assert_array_equal(back["extra"]["num_consistent"],
                                  cloud.attributes["num_consistent"])
    assert back["extra"]["num_consistent"].dtype == np.int32
    np.testing.assert_array_equal(back["point_source_id"], cloud.attributes["view"])
    assert sorted(back["extra"]) == ["c_geo", "num_consistent"]   # no view dim, no normals
    with laspy.open(tmp_path / name) as f:
        header = f.header
        assert str(header.version) == "1.4" and header.point_format.id == 7
        assert header.point_count == 3000
        assert header.are_points_compressed == name.endswith(".laz")
        np.testing.assert_allclose(header.scales, 0.001)
        np.testing.assert_allclose(header.mins, cloud.points.min(axis=0), atol=0.0005 + 1e-9)
        np.testing.assert_allclose(header.maxs, cloud.points.max(axis=0), atol=0.0005 + 1e-9)
        np.testing.assert_array_equal(header.mins, back["points"].min(axis=0))
        np.testing.assert_array_equal(header.maxs, back["points"].max(axis=0))
        assert header.number_of_points_by_return[0] == 3000   # every point is return 1 of 1
        ranges = {s.format_name(): (s.min[0], s.max[0])       # what lasinfo shows per dimension
                  for s in header.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs}
    for attribute in ("c_geo", "num_consistent"):
        values = cloud.attributes[attribute]
        assert ranges[attribute] == (values.min(), values.max())


def test_to_product_maps_the_points_written(tmp_path):
    cloud = _cloud(500)
    swap = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    _, back = _convert(tmp_path, cloud, to_product=lambda p: p @ swap.T + UTM)
    np.testing.assert_allclose(back["points"], cloud.points @ swap.T + UTM, atol=0.0005 + 1e-9)


def test_utm_coordinates_keep_millimetres_and_a_round_offset(tmp_path):
    cloud = _cloud(2000, shift=UTM)
    _, back = _convert(tmp_path, cloud)
    np.testing.assert_allclose(back["points"], cloud.points, rtol=0, atol=0.0005 + 1e-9)
    with laspy.open(tmp_path / "merged.laz") as f:
        offsets = f.header.offsets
    np.testing.assert_array_equal(offsets % 1000, 0)
    assert (offsets <= cloud.points.min(axis=0)).all()
    assert (cloud.points.min(axis=0) - offsets < 1000).all()


def test_layout_raises_the_scale_only_for_extents_int32_cannot_hold_at_1mm():
    assert las_layout(UTM, UTM + [2000, 2000, 100], {}).scale == (0.001,) * 3
    assert las_layout(UTM, UTM + [2000, 2000, 100], {}).offset == (500000.0, 5000000.0, 0.0)
    wide = las_layout([0, 0, 0], [3.0e6, 10, 10], {})      # 3000 km: 1 mm would overflow int32
    assert wide.scale == (0.01,) * 3
    assert 3.0e6 / wide.scale[0] < np.iinfo(np.int32).max
    assert las_layout([0, 0, 0], [3.0e8, 1, 1], {}).scale == (1.0,) * 3
    with pytest.raises(ValueError, match="finite"):
        las_layout([0, 0, np.nan], [1, 1, 1], {})
    with pytest.raises(ValueError, match="finite"):
        las_layout([0, 0, 0], [1, np.inf, 1], {})


def test_crs_is_written_as_wkt_and_only_when_given(tmp_path):
    cloud = _cloud(100, shift=UTM)
    _, back = _convert(tmp_path, cloud, crs_wkt=pyproj.CRS.from_epsg(32632).to_wkt())
    assert pyproj.CRS.from_wkt(back["crs_wkt"]).to_epsg() == 32632
    with laspy.open(tmp_path / "merged.laz") as f:
        assert f.header.global_encoding.wkt
        assert len(f.header.vlrs.get("WktCoordinateSystemVlr")) == 1
    _, plain = _convert(tmp_path, cloud, "plain.laz")
    assert plain["crs_wkt"] is None
    with laspy.open(tmp_path / "plain.laz") as f:
        assert not f.header.global_encoding.wkt
        assert f.header.vlrs.get("WktCoordinateSystemVlr") == []
    with pytest.raises(ValueError, match="not a CRS"):
        ply_to_las(tmp_path / "merged.ply", tmp_path / "bad.laz", crs_wkt="EPSG:no-such")
    assert not (tmp_path / "bad.laz").exists()


def test_view_indices_past_uint16_go_to_a_view_dimension(tmp_path):
    cloud = _cloud(400, max_view=40)
    views = cloud.attributes["view"]
    views[:4] = [65534, 65535, 70000, 2**31 - 1]
    _, back = _convert(tmp_path, cloud)
    np.testing.assert_array_equal(back["extra"]["view"], views)
    assert back["extra"]["view"].dtype == np.uint32
    np.testing.assert_array_equal(back["point_source_id"], np.minimum(views, 65535))
    np.testing.assert_array_equal(back["view"], views)
    views[:4] = 65534                              # the largest index that still fits
    _, fits = _convert(tmp_path, cloud, "fits.laz")
    assert "view" not in fits["extra"]
    np.testing.assert_array_equal(fits["point_source_id"], views)
    views[0] = 65535                               # 65535 itself means "see view"
    _, marker = _convert(tmp_path, cloud, "marker.laz")
    np.testing.assert_array_equal(marker["extra"]["view"], views)


@pytest.mark.parametrize("name", ["merged.laz", "merged.las"])
def test_chunked_output_is_identical_to_one_chunk(tmp_path, name):
    write_ply(tmp_path / "merged.ply", _cloud(3500, shift=UTM))
    (tmp_path / "small").mkdir()
    ply_to_las(tmp_path / "merged.ply", tmp_path / "small" / name, chunk_points=1000)
    ply_to_las(tmp_path / "merged.ply", tmp_path / name, chunk_points=1 << 20)
    assert (tmp_path / "small" / name).read_bytes() == (tmp_path / name).read_bytes()


@pytest.mark.parametrize("max_view", [40, 70000])
def test_known_bounds_give_the_file_of_two_passes(tmp_path, max_view):
    """The merge passes the bounds its tiles recorded: one pass over the cloud, same bytes."""
    cloud = _cloud(3000, shift=UTM, max_view=max_view)
    write_ply(tmp_path / "merged.ply", cloud)
    swap = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    to_product = lambda p: p @ swap.T + 1000.0   # noqa: E731
    product, views = to_product(cloud.points), cloud.attributes["view"]
    tiles = np.array_split(np.arange(3000), 3)   # per tile, as the fuse markers hold them
    bounds = (np.min([product[t].min(axis=0) for t in tiles], axis=0),
              np.max([product[t].max(axis=0) for t in tiles], axis=0),
              max(int(views[t].max()) for t in tiles))
    ply_to_las(tmp_path / "merged.ply", tmp_path / "two.laz", to_product=to_product,
               chunk_points=1000)
    ply_to_las(tmp_path / "merged.ply", tmp_path / "one.laz", to_product=to_product,
               chunk_points=1000, bounds=bounds)
    assert (tmp_path / "one.laz").read_bytes() == (tmp_path / "two.laz").read_bytes()


def test_failed_write_leaves_no_file_and_the_old_one_intact(tmp_path):
    write_ply(tmp_path / "merged.ply", _cloud(3000))
    target = tmp_path / "merged.laz"
    target.write_bytes(b"previous product")
    calls = []

    def failing_transform(points):   # 3 chunks for the bounds, then 1 written, then fail
        calls.append(len(points))
        if len(calls) == 3 + 2:
            raise RuntimeError("disk full")
        return points

    with pytest.raises(RuntimeError, match="disk full"):
        ply_to_las(tmp_path / "merged.ply", target, to_product=failing_transform,
                   chunk_points=1000)
    assert target.read_bytes() == b"previous product"
    layout = las_layout([0, 0, 0], [1, 1, 1], {})
    with pytest.raises(KeyboardInterrupt):
        with LasWriter(tmp_path / "fresh.las", layout) as writer:
            writer.write(np.full((10, 3), 0.5))
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["merged.laz", "merged.ply"]


def test_cloud_without_colours_gets_black_and_an_empty_cloud_a_valid_file(tmp_path):
    cloud = _cloud(300, colors=False)
    _, back = _convert(tmp_path, cloud)
    np.testing.assert_array_equal(back["colors"], 0)
    np.testing.assert_allclose(back["points"], cloud.points, atol=0.0005 + 1e-9)
    empty = PlyCloud(points=np.zeros((0, 3)), attributes={"view": np.zeros(0, np.int32)})
    count, nothing = _convert(tmp_path, empty, "empty.laz")
    assert count == 0 and nothing["points"].shape == (0, 3)
    with laspy.open(tmp_path / "empty.laz") as f:
        assert f.header.point_count == 0 == read_las_point_count(tmp_path / "empty.laz")
        np.testing.assert_array_equal(f.header.mins, 0)


def test_bad_inputs_are_named(tmp_path):
    body = np.zeros(2, dtype=[("a", "<f8"), ("b", "<f8"), ("z", "<f8")]).tobytes()
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty double a\n"
              "property double b\nproperty double z\nend_header\n")
    (tmp_path / "noxy.ply").write_bytes(header.encode() + body)
    with pytest.raises(ValueError, match=r"noxy\.ply.*no x/y"):
        ply_to_las(tmp_path / "noxy.ply", tmp_path / "out.laz")
    write_ply(tmp_path / "merged.ply", _cloud(10))
    with pytest.raises(ValueError, match=r"out\.xyz.*\.las or \.laz"):
        ply_to_las(tmp_path / "merged.ply", tmp_path / "out.xyz")
    nan = _cloud(10)
    nan.points[3, 1] = np.nan
    write_ply(tmp_path / "nan.ply", nan)
    with pytest.raises(ValueError, match=r"nan\.ply: 1 points have non-finite"):
        ply_to_las(tmp_path / "nan.ply", tmp_path / "out.laz")
    assert not (tmp_path / "out.laz").exists()


@pytest.mark.parametrize("name", ["merged.laz", "merged.las"])
def test_point_count_is_read_from_the_header_and_cut_files_are_refused(tmp_path, name):
    count, _ = _convert(tmp_path, _cloud(1200), name)
    assert read_las_point_count(tmp_path / name) == count == 1200
    data = (tmp_path / name).read_bytes()
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / name).write_bytes(data[:len(data) // 2])
    with pytest.raises(ValueError, match="truncated"):
        read_las_point_count(tmp_path / "cut" / name)
    (tmp_path / "cut" / name).write_bytes(b"PK\x03\x04 not a point cloud")
    with pytest.raises(ValueError, match="not a readable LAS"):
        read_las_point_count(tmp_path / "cut" / name)
