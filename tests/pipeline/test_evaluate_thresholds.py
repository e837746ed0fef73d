"""``vgf-eval --thresholds``: Table 2's accuracies within any metres (indoors 0.5 / 1 / 2 m)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import data as D
from pipeline.evaluate import Acc, acc_key, main


def test_acc_counts_cells_within_each_threshold() -> None:
    gt = np.zeros((1, 1, 1, 2, 2), np.float32)
    pred = gt + np.array([0.3, 0.8, 1.5, 4.0], np.float32).reshape(1, 1, 1, 2, 2)
    batch = {"gt": gt, "prior": gt, "gt_valid": np.ones_like(gt), "style": ["indoor_hall"]}
    acc = Acc((0.5, 1.0, 2.0))
    acc.add(pred, batch)
    row = next(r for r in acc.rows("m") if r["style"] == "all")
    assert [row[acc_key(t)] for t in (0.5, 1.0, 2.0)] == pytest.approx([0.25, 0.5, 0.75])
    assert row["l1_m"] == pytest.approx((0.3 + 0.8 + 1.5 + 4.0) / 4)
    assert acc_key(3.0) == "acc_3m" and acc_key(0.5) == "acc_0.5m"  # the outdoor keys are unchanged


def test_cli_thresholds_in_table_and_json(tmp_path) -> None:
    data = D.write_synthetic_dataset(tmp_path / "ds", {"test": 1}, n_seq=2, T=2)
    out = tmp_path / "ev"
    assert (
        main(
            [
                "--data",
                str(data),
                "--out",
                str(out),
                "--thresholds",
                "0.5",
                "1",
                "2",
                "--json",
                str(tmp_path / "t.json"),
            ]
        )
        == 0
    )
    md = (out / "table2.md").read_text()
    assert "<0.5 m | <1 m | <2 m" in md
    j = json.loads((tmp_path / "t.json").read_text())
    assert j["config"]["thresholds_m"] == [0.5, 1.0, 2.0]
    prior = next(r for r in j["rows"] if r["method"] == "prior" and r["style"] == "all")
    assert 0.0 <= prior["acc_0.5m"] <= prior["acc_1m"] <= prior["acc_2m"] <= 1.0
    assert "acc_3m" not in prior
