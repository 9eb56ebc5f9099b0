"""``companion bench depth-model`` without the optional bench extra: a clear message naming it."""

from __future__ import annotations

import subprocess
import sys


def test_missing_bench_extra_names_it(tmp_path):
    # torch hidden from the import system: the cache is empty, so the network would have to be built
    code = ("import sys; sys.modules['torch'] = None; sys.modules['transformers'] = None; "
            "from companion.perception.bench_model import main; "
            f"sys.exit(main(['--cache-dir', {str(tmp_path)!r}, '--input', '28x42']))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "'bench' extra" in p.stderr and "torch" in p.stderr


def test_bad_input_size_is_rejected(tmp_path):
    from companion.perception.bench_model import main

    assert main(["--cache-dir", str(tmp_path), "--input", "300x406"]) == 2


def test_shipped_model_is_timed_on_each_thread_count(capsys):
    import json

    from companion.perception.bench_model import main

    assert main(["--model", "shipped", "--threads", "1,2", "--runs", "1", "--warmup", "0", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert set(r["by_threads"]) == {"1", "2"} and set(r["latency_ms"]) == {"238x322"}
    assert r["params"] == 578033  # the weights stored in the file (MODEL_CARD.md)


def test_a_missing_model_file_is_named(tmp_path, capsys):
    from companion.perception.bench_model import main

    assert main(["--model", str(tmp_path / "none.onnx")]) == 2
    assert "no such ONNX file" in capsys.readouterr().err
