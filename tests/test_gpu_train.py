"""The prepared GPU run (bench/gpu_train.py), on the CPU with a tiny step count."""
from __future__ import annotations

import json

import torch

from bench.gpu_train import main

from conftest import synthetic_corpus


def test_the_gpu_run_trains_from_a_checkpoint_by_the_clock_and_resumes(small_ckpt, tmp_path):
    (tmp_path / "data").mkdir()
    data = synthetic_corpus(tmp_path / "data")
    out = tmp_path / "run"
    start = int(torch.load(small_ckpt, map_location="cpu", weights_only=True)["step"])
    assert main(["--out", str(out), "--from", str(small_ckpt), "--minutes", "0", "--steps", str(start + 50),
                 "--data", str(data), "--device", "cpu", "--workers", "0"]) == 0
    first = json.loads((out / "summary.json").read_text())
    assert (first["start_step"], first["end_step"]) == (start, start + 1)      # one step: the clock ran out
    assert (out / "meshfim-tiny.pt").is_file() and len((out / "log.jsonl").read_text().splitlines()) == 1
    again = ["--out", str(out), "--from", str(out / "ckpt.pt"), "--minutes", "0", "--steps", str(start + 50),
             "--data", str(data), "--device", "cpu", "--workers", "0"]
    assert main(again + ["--order", "front"]) == 0
    second = json.loads((out / "summary.json").read_text())
    assert second["end_step"] == start + 2 and (first["order"], second["order"]) == ("sorted", "front")
    ck = torch.load(out / "ckpt.pt", map_location="cpu", weights_only=True)
    assert ck["opt"] is not None and ck["step"] == start + 2


def test_the_gpu_run_says_so_in_one_line_where_there_is_no_cuda(tmp_path, capsys):
    if torch.cuda.is_available():
        return
    assert main(["--out", str(tmp_path / "x"), "--device", "cuda"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
