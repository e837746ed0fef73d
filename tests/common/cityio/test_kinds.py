"""``common.cityio.kind_of``: which importer a file or folder goes to."""

import pytest

from common.cityio import CityImportError, kind_of


def test_files_by_suffix(tmp_path):
    for name, kind in [("a.laz", "las"), ("a.LAS", "las"), ("m.city.json", "cityjson"), ("b.gml", "citygml"),
                       ("b.xml", "citygml"), ("h.tif", "raster"), ("h.TIFF", "raster")]:  # fmt: skip
        assert kind_of(tmp_path / name) == kind
    with pytest.raises(CityImportError, match="unknown city file kind"):
        kind_of(tmp_path / "scan.e57")


@pytest.mark.parametrize(
    "files, kind",
    [(["t1.laz", "t2.laz", "README.md"], "las"), (["a.gml", "b.xml", "LICENSE"], "citygml")],
)
def test_a_folder_is_the_kind_of_its_tiles(tmp_path, files, kind):
    for f in files:
        (tmp_path / f).write_text("x")
    assert kind_of(tmp_path) == kind


@pytest.mark.parametrize("files", [[], ["README.md"], ["a.laz", "b.gml"]])
def test_a_folder_of_no_or_mixed_tiles_is_refused(tmp_path, files):
    for f in files:
        (tmp_path / f).write_text("x")
    with pytest.raises(CityImportError, match="one kind"):
        kind_of(tmp_path)
