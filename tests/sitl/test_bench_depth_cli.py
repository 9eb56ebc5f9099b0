"""``companion bench depth``: bad input is named with exit code 2 before any sequence runs."""

from __future__ import annotations

from sitl.harness.bench_depth import main


def test_a_bad_resolution_is_named(capsys):
    assert main(["--resolution", "320by240"]) == 2
    assert "--resolution must be WIDTHxHEIGHT" in capsys.readouterr().err


def test_a_missing_network_file_is_named(tmp_path, capsys):
    assert main(["--backend", "onnx", "--model", str(tmp_path / "none.onnx")]) == 2
    assert "none.onnx" in capsys.readouterr().err
