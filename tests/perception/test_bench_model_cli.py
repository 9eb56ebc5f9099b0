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
