"""bf16 autocast only where the device runs bf16 natively; elsewhere fp32 with a note."""

import torch

from grpo_core import train_common as tc


def _clear():
    tc.bf16_native.cache_clear()
    tc._warn_no_bf16.cache_clear()


def test_x86_flags_decide_without_timing(monkeypatch):
    monkeypatch.setattr(tc, "_bf16_matmul_faster", lambda: (_ for _ in ()).throw(AssertionError("timed")))
    for flags, want in [({"avx2", "fma"}, False), ({"avx2", "avx512f", "avx512_bf16"}, True),
                        ({"avx512f", "amx_tile", "amx_bf16"}, True), (set(), False)]:
        _clear()
        monkeypatch.setattr(tc, "_x86_cpu_flags", lambda f=flags: f)
        assert tc.bf16_native("cpu") is want, flags
    _clear()


def test_without_cpu_flags_the_timing_decides(monkeypatch):
    monkeypatch.setattr(tc, "_x86_cpu_flags", lambda: None)
    for faster in (True, False):
        _clear()
        monkeypatch.setattr(tc, "_bf16_matmul_faster", lambda f=faster: f)
        assert tc.bf16_native("cpu") is faster
    _clear()


def test_cpuinfo_flags_parse(tmp_path, monkeypatch):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: X\nflags\t\t: fpu sse2 avx2 amx_bf16\n\nprocessor\t: 1\n")
    real_open = open
    monkeypatch.setattr("builtins.open", lambda path, *a, **k: real_open(info if path == "/proc/cpuinfo" else path,
                                                                         *a, **k))
    assert tc._x86_cpu_flags() == {"fpu", "sse2", "avx2", "amx_bf16"}
    info.write_text("processor\t: 0\nFeatures\t: fp asimd bf16\n")  # aarch64 has no "flags" line
    assert tc._x86_cpu_flags() is None


def test_autocast_falls_back_to_fp32_with_one_note(monkeypatch, capsys):
    dev = torch.device("cpu")
    w = torch.randn(8, 8)
    x = torch.randn(2, 8)
    _clear()
    monkeypatch.setattr(tc, "bf16_native", lambda device_type: False)
    for _ in range(2):
        with tc.autocast(dev, True):
            assert (x @ w).dtype == torch.float32
    err = capsys.readouterr().err
    assert err.count("no native bf16") == 1 and "running in fp32" in err
    monkeypatch.setattr(tc, "bf16_native", lambda device_type: True)
    with tc.autocast(dev, True):
        assert (x @ w).dtype == torch.bfloat16
    with tc.autocast(dev, False):
        assert (x @ w).dtype == torch.float32
    assert capsys.readouterr().err == ""
    tc._warn_no_bf16.cache_clear()
