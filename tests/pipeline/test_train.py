"""Training: memory carry, a tiny run lowers the loss, resume, DDP with two gloo processes."""

from __future__ import annotations

import json

import pytest
import torch

from pipeline import data as D
from pipeline.train import Rollout, carry_memory, main, sequence_loss
from services.mapper.model import build_model, load_model
from services.mapper.model_config import make_config

torch.set_num_threads(1)

FAST = ["--optim", "adam", "--batch-size", "2", "--no-progress", "--log-every", "1"]
"""vgf-train options of the small CLI runs below."""


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return D.write_synthetic_dataset(tmp_path_factory.mktemp("ds"), {"train": 2, "val": 1}, n_seq=4, T=4)


def test_carry_memory_uses_index_and_prior() -> None:
    prev = torch.arange(16, dtype=torch.float32).reshape(1, 1, 4, 4)
    prior = torch.full((1, 1, 4, 4), -1.0)
    known = torch.zeros(1, 1, 4, 4)
    idx = torch.full((1, 4, 4), -1, dtype=torch.int64)
    idx[0, 0, 0], idx[0, 2, 3] = 5, 15
    hm, kn = carry_memory(prev, idx, prior, known)
    assert float(hm[0, 0, 0, 0]) == 5.0 and float(hm[0, 0, 2, 3]) == 15.0
    assert float(hm[0, 0, 1, 1]) == -1.0  # -1: from the prior
    assert float(kn.sum()) == 2.0


def test_rollout_carries_memory_only_for_memory_variants(synth) -> None:
    shard = D.load_shard(D.list_shards(synth, "train")[0])
    batch = D.sequence_tensors(shard, [0, 1])
    for variant, memory in (("fusion", False), ("full", True)):
        model = build_model(make_config("lite", variant)).eval()
        with torch.no_grad():
            out, _, off = Rollout(model)(batch)
        assert out.shape == (2, 4, 1, 20, 20) and off.shape == (2, 4, 3)
        if memory:  # untrained residual model = identity: carried cells equal the previous output
            idx = batch["carry_idx"][:, 1].reshape(2, -1)
            prev = out[:, 0].reshape(2, -1)
            ok = idx >= 0
            got = out[:, 1].reshape(2, -1)[ok]
            assert torch.allclose(got, torch.gather(prev, 1, idx.clamp(min=0))[ok], atol=1e-4)


@pytest.mark.parametrize("variant,lr", [("full", 2e-3), ("fusion", 3e-3)])
def test_tiny_training_lowers_loss(synth, variant: str, lr: float) -> None:
    """A few Adam steps on one batch lower its L1. The prior is the truth + 4 m, an error the
    residual model (which starts as the identity) can only remove by learning."""
    torch.manual_seed(0)
    shard = D.load_shard(D.list_shards(synth, "train")[0])
    batch = D.sequence_tensors(shard, [0, 1])
    batch["prior"] = batch["gt"] + 4.0
    batch["known"] = torch.ones_like(batch["known"])
    model = build_model(make_config("lite", variant)).train()
    runner = Rollout(model)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(5):
        o, c, _ = runner(batch)
        loss = sequence_loss(o, c, batch, 0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    with torch.no_grad():
        o, c, _ = runner(batch)
    after = float(sequence_loss(o, c, batch, 0.0))
    assert after < 0.7 * losses[0], losses + [after]


def test_cli_run_resume_and_outputs(synth, tmp_path) -> None:
    out = tmp_path / "run"
    common = [
        "--data",
        str(synth),
        "--out",
        str(out),
        *FAST,
        "--max-val-seqs",
        "2",
        "--variant",
        "fusion_memory",
    ]
    assert main(common + ["--epochs", "1"]) == 0
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["epoch"] == 1
    assert main(common + ["--epochs", "2", "--resume"]) == 0
    recs = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    epochs = [r for r in recs if r["kind"] == "epoch"]
    assert [r["epoch"] for r in epochs] == [1, 2]
    assert all(r["kp_source"] == "slam" for r in epochs)
    step_recs = [r for r in recs if r["kind"] == "step"]
    assert all(r["kp_source"] == "slam" and r["train_l1"] > 0 for r in step_recs)
    steps = [r["step"] for r in step_recs]
    assert steps == sorted(steps) and steps[-1] == 8  # 2 epochs x (8 sequences / batch 2), resumed at 4
    assert (out / "loss.png").stat().st_size > 1000
    model, cfg = load_model(out / "final.pt")
    assert cfg.variant == "fusion_memory" and model.cfg == cfg and not model.training


def test_lr_schedule_paper_default() -> None:
    from pipeline.train import TrainConfig, lr_at, parse_args

    a = parse_args(["--data", "x", "--out", "y"])
    assert a == TrainConfig(data="x", out="y")
    assert a.optim == "sgd" and a.epochs == 30 and a.momentum == 0.9
    assert lr_at(a, 0) == pytest.approx(1e-3) and lr_at(a, 14) == pytest.approx(1e-3)
    assert lr_at(a, 15) == pytest.approx(1e-4) and lr_at(a, 29) == pytest.approx(1e-4)


@pytest.mark.slow
def test_ddp_two_gloo_processes(synth, tmp_path) -> None:
    out = tmp_path / "ddp"
    rc = main(
        [
            "--data",
            str(synth),
            "--out",
            str(out),
            "--optim",
            "adam",
            "--batch-size",
            "2",
            "--epochs",
            "1",
            "--no-progress",
            "--log-every",
            "1",
            "--max-val-seqs",
            "1",
            "--spawn",
            "2",
            "--variant",
            "fusion",
        ]
    )
    assert rc == 0
    recs = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    # 2 train shards dealt one per rank: 4 sequences / batch 2 = 2 synchronised steps
    assert [r["step"] for r in recs if r["kind"] == "step"] == [1, 2]
    assert (out / "final.pt").exists()


def test_init_and_extra_train(synth, tmp_path) -> None:
    """--init starts from a checkpoint's weights (lr 0 keeps them), --extra-train adds a dataset's
    train shards (twice the steps), and a checkpoint of another model config is refused."""
    base = [*FAST, "--max-val-seqs", "1"]
    first = tmp_path / "first"
    assert (
        main(["--data", str(synth), "--out", str(first), "--epochs", "1", "--variant", "fusion"] + base) == 0
    )
    other = D.write_synthetic_dataset(tmp_path / "ds2", {"train": 1, "val": 0}, n_seq=4, T=4)
    tuned = tmp_path / "tuned"
    args = ["--data", str(synth), "--extra-train", str(other), "--out", str(tuned), "--epochs", "1"]
    args += ["--variant", "fusion", "--init", str(first / "final.pt"), "--lr", "0"] + base
    assert main(args) == 0
    a = torch.load(first / "final.pt", weights_only=False)["model"]
    b = torch.load(tuned / "final.pt", weights_only=False)["model"]
    params = [k for k in a if "running_" not in k and "num_batches" not in k]  # batch-norm stats move
    assert a.keys() == b.keys() and len(params) > 10
    assert all(torch.equal(a[k], b[k]) for k in params)
    recs = [json.loads(x) for x in (tuned / "metrics.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in recs if r["kind"] == "step") == 6  # (8 + 4 sequences) / batch 2
    bad = ["--data", str(synth), "--out", str(tmp_path / "bad"), "--epochs", "1", "--variant", "full"]
    with pytest.raises(ValueError, match="config"):
        main(bad + ["--init", str(first / "final.pt")] + base)


def test_under_weight_makes_the_l1_asymmetric() -> None:
    from pipeline.train import masked_l1

    gt = torch.zeros(1, 1, 2, 2)
    ok = torch.ones_like(gt)
    pred = torch.tensor([[[[-2.0, 1.0], [0.0, 3.0]]]])  # one cell 2 m under, two over (1 m, 3 m)
    assert float(masked_l1(pred, gt, ok)) == pytest.approx(6.0 / 4)
    assert float(masked_l1(pred, gt, ok, under_weight=3.0)) == pytest.approx((3 * 2.0 + 1.0 + 0.0 + 3.0) / 4)
    # the minimiser over a constant prediction is the 0.75 quantile of the targets with weight 3
    t = torch.arange(100, dtype=torch.float32).reshape(1, 1, 10, 10)
    c = torch.linspace(0, 99, 991)
    best = min(c, key=lambda v: float(masked_l1(torch.full_like(t, float(v)), t, torch.ones_like(t), 3.0)))
    assert 72.0 <= float(best) <= 76.0


def test_keep_weight_weighs_the_cells_the_prior_had_right() -> None:
    """Two cells: the prior was right on the first (0.5 m off) and 10 m off on the second; the model
    is 4 m off on the first and 2 m on the second. keep_weight 3 gives the first 3/4 of the weight."""
    gt = torch.zeros(1, 1, 1, 1, 2)
    batch = {
        "gt": gt,
        "gt_valid": torch.ones_like(gt),
        "prior": torch.tensor([0.5, 10.0]).reshape(1, 1, 1, 1, 2),
        "known": torch.ones_like(gt),
    }
    out = torch.tensor([4.0, 2.0]).reshape(1, 1, 1, 1, 2)
    assert float(sequence_loss(out, out, batch, 0.0)) == pytest.approx(3.0)
    assert float(sequence_loss(out, out, batch, 0.0, keep_weight=1.0)) == pytest.approx(3.0)
    assert float(sequence_loss(out, out, batch, 0.0, keep_weight=3.0)) == pytest.approx(3.5)
    batch["known"] = torch.zeros_like(gt)  # an unknown prior cell is never "right"
    assert float(sequence_loss(out, out, batch, 0.0, keep_weight=3.0)) == pytest.approx(3.0)


def test_init_weights_starts_an_rgbd_model_as_its_rgb_checkpoint() -> None:
    import dataclasses

    from pipeline.train import init_weights
    from services.mapper.model import dummy_inputs

    torch.manual_seed(0)
    rgb = build_model(make_config("lite", "full")).eval()
    rgbd = build_model(make_config("lite", "full", depth=True)).eval()
    init_weights(rgbd, rgb.cfg, rgb.state_dict())
    x = dummy_inputs(rgbd.cfg, batch=2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = rgb(**{k: v for k, v in x.items() if k != "depth"})
        b = rgbd(**x)
    for u, v in zip(a, b):
        assert torch.allclose(u, v, atol=1e-5)
    with pytest.raises(ValueError, match="beyond depth"):
        init_weights(rgbd, dataclasses.replace(rgb.cfg, channels=16), rgb.state_dict())


def test_train_config_keeps_the_cli_names_and_checks_its_values(tmp_path) -> None:
    from pipeline.train import parse_args

    a = parse_args(["--data", "x", "--out", "y", "--extra-train", "m1", "m2", "--no-progress", "--depth"])
    assert a.extra_train == ["m1", "m2"] and not a.progress and a.depth and a.keypoints == "auto"
    a = parse_args(["--data", "x", "--out", "y", "--model-config", "c.json", "--cache-shards", "--resume"])
    assert a.model_config == "c.json" and a.cache_shards and a.resume
    (tmp_path / "t.toml").write_text('data = "d"\nout = "o"\nepochs = 3\n')
    a = parse_args(["--config", str(tmp_path / "t.toml"), "--epochs", "5"])
    assert (a.data, a.out, a.epochs) == ("d", "o", 5)
    for bad in (["--variant", "max"], ["--keypoints", "gps"], ["--epochs", "0"], []):
        with pytest.raises(SystemExit):
            parse_args((["--data", "x", "--out", "y"] if bad else ["--data", "x"]) + bad)
