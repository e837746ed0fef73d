"""The optional ``crs`` of HeightMap, HeightMapTile and MapInfo: round trips, absent by default (the
bytes of a map without one are unchanged), and bad values refused with ProtoError naming the field."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from pyproj import CRS

from proto import HeightMap, HeightMapTile, MapInfo, ProtoError, decode, encode
from proto.messages import MAX_CRS_CHARS

UTM33_WKT = CRS.from_epsg(32633).to_wkt()
"""A real WKT2 (PROJCRS[...]), as GDAL/pyproj write it (~1.7 KB)."""
UTM33_WKT1 = CRS.from_epsg(32633).to_wkt("WKT1_GDAL")
COMPOUND_WKT = CRS.from_user_input("EPSG:32633+5773").to_wkt(pretty=True)
"""Multi-line WKT2 of a compound (projected + vertical) CRS."""


def height_map(**kw) -> HeightMap:
    h = np.arange(12, dtype=np.float32).reshape(3, 4)
    base = dict(
        drone_id="d1", version=2, x0=500000.0, y0=5500000.0, res=2.0, heights=h,
        confidence=np.ones_like(h), stamp=5.0,
    )  # fmt: skip
    return HeightMap(**{**base, **kw})


def tile(**kw) -> HeightMapTile:
    h = np.zeros((2, 2), np.float32)
    base = dict(
        drone_id="d1", version=3, x0=500000.0, y0=5500000.0, res=2.0, grid_rows=8, grid_cols=8,
        row0=1, col0=2, heights=h, confidence=h, stamp=5.0,
    )  # fmt: skip
    return HeightMapTile(**{**base, **kw})


def info(**kw) -> MapInfo:
    return MapInfo(**{**dict(drone_id="d1", state="mapping", epoch=1, version=2, stamp=5.0), **kw})


MAKERS = {"HeightMap": height_map, "HeightMapTile": tile, "MapInfo": info}


@pytest.mark.parametrize("name", list(MAKERS))
@pytest.mark.parametrize(
    "crs", ["EPSG:32633", "OGC:CRS84", "IAU_2015:30100", UTM33_WKT, UTM33_WKT1, COMPOUND_WKT]
)
def test_crs_round_trips(name, crs):
    msg = MAKERS[name](crs=crs)
    back = decode(encode(msg), type(msg))
    assert back.crs == crs
    assert back == msg
    assert CRS.from_user_input(back.crs) == CRS.from_user_input(crs)  # still the same CRS to pyproj


@pytest.mark.parametrize("name", list(MAKERS))
def test_no_crs_is_absent_from_the_wire(name):
    """A map without a CRS encodes exactly as before the field existed: old receivers read it."""
    for none in (None, ""):
        msg = MAKERS[name](crs=none)
        assert msg.crs is None
        wire = msgpack.unpackb(encode(msg), raw=False)
        assert "crs" not in wire
        assert decode(encode(msg), type(msg)).crs is None


def test_empty_crs_on_the_wire_means_none():
    obj = msgpack.unpackb(encode(height_map()), raw=False)
    obj["crs"] = ""
    assert decode(msgpack.packb(obj, use_bin_type=True), HeightMap).crs is None


@pytest.mark.parametrize(
    "bad, reason",
    [
        (32633, "expected str"),
        (b"EPSG:32633", "expected str"),
        ("32633", "neither AUTHORITY:CODE"),
        ("EPSG:", "neither AUTHORITY:CODE"),
        ("EPSG:326 33", "neither AUTHORITY:CODE"),
        ("+proj=utm +zone=33 +datum=WGS84", "neither AUTHORITY:CODE"),
        ('{"type": "ProjectedCRS"}', "neither AUTHORITY:CODE"),
        ("WGS 84 / UTM zone 33N", "neither AUTHORITY:CODE"),
        ('UNIT["metre",1]', "neither AUTHORITY:CODE"),  # WKT, but not of a CRS
        (" EPSG:32633", "whitespace"),
        ("EPSG:32633\n", "whitespace"),
        ("EPSG:\x0032633", "control characters"),
        (UTM33_WKT[:-1], "unbalanced brackets"),
        (UTM33_WKT + "]", "after the closing bracket"),
        (UTM33_WKT + ',UNIT["metre",1]', "after the closing bracket"),
        ('PROJCRS["unterminated]', "unterminated quoted text"),
        ("PROJCRS[" + "x" * MAX_CRS_CHARS + "]", f"longer than {MAX_CRS_CHARS}"),
    ],
)
@pytest.mark.parametrize("name", list(MAKERS))
def test_bad_crs_refused_on_construction_and_decode(name, bad, reason):
    with pytest.raises(ProtoError) as e:
        MAKERS[name](crs=bad)
    assert e.value.msg_type == name and e.value.field == "crs"
    assert reason in e.value.reason
    obj = msgpack.unpackb(encode(MAKERS[name]()), raw=False)
    obj["crs"] = bad
    with pytest.raises(ProtoError) as e:
        decode(msgpack.packb(obj, use_bin_type=True), MAKERS[name]().__class__)
    assert e.value.field == "crs"


def test_quoted_brackets_do_not_count():
    """Brackets and doubled quotes inside quoted WKT text are text, not structure."""
    wkt = 'LOCAL_CS["site ]) ""north"" grid (local)",UNIT["metre",1]]'
    assert height_map(crs=wkt).crs == wkt
    assert decode(encode(height_map(crs=wkt)), HeightMap).crs == wkt


def test_the_longest_crs_fits_and_the_decoder_bounds_it_before_checking():
    longest = 'LOCAL_CS["' + "x" * (MAX_CRS_CHARS - 12) + '"]'
    assert len(longest) == MAX_CRS_CHARS
    assert decode(encode(height_map(crs=longest)), HeightMap).crs == longest
    obj = msgpack.unpackb(encode(height_map()), raw=False)
    obj["crs"] = "E" * (10 * MAX_CRS_CHARS)
    with pytest.raises(ProtoError, match="longer than"):
        decode(msgpack.packb(obj, use_bin_type=True), HeightMap)
