"""Small scenes shared by the simulator tests (kept small: the whole folder runs in well under a minute)."""

import numpy as np
import pytest

from sim import city as C


def box_city(box=(40.0, 50.0, 45.0, 55.0, 12.0), size=(100.0, 100.0), res=0.5) -> C.City:
    """A flat 100 m x 100 m scene with one box building ``(xa, xb, ya, yb, height)``, origin (0, 0)."""
    W, H = int(size[0] / res), int(size[1] / res)
    h = np.zeros((H, W), np.float32)
    xa, xb, ya, yb, hb = box
    h[int(ya / res) : int(yb / res), int(xa / res) : int(xb / res)] = hb
    inst = (h > 0).astype(np.int32)
    sem = np.where(h > 0, C.BUILDING, C.ROAD).astype(np.uint8)
    return C.City(
        style="box",
        seed=0,
        res=res,
        origin=(0.0, 0.0),
        heights=h,
        semantic=sem,
        instance=inst,
        colors=np.array([[0, 0, 0], [180, 170, 160]], np.uint8),
        material=np.array([0, 2], np.uint8),
    )


@pytest.fixture(scope="session")
def small_city() -> C.City:
    return C.generate("highrise_grid", 3, size_m=256)


@pytest.fixture(scope="session")
def medium_city() -> C.City:
    return C.generate("midrise_trees", 5, size_m=512)
