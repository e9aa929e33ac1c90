"""CPU identity (distinajax/hardware.py): what benchmarks record and bfloat16 depends on."""

from __future__ import annotations

from distinajax import hardware
from distinajax.hardware import cpu_identity, describe_cpu

ZEN4 = """processor	: 0
vendor_id	: AuthenticAMD
cpu family	: 25
model		: 17
model name	: AMD EPYC 9R14 96-Core Processor
flags		: fpu sse2 avx2 fma avx512f avx512_vnni avx512_bf16 sha_ni

processor	: 1
model name	: another CPU listed after the first
"""


def test_reads_the_first_cpu_and_its_bfloat16_units(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(ZEN4)
    c = cpu_identity.__wrapped__(str(info))
    assert c["model"] == "AMD EPYC 9R14 96-Core Processor"
    assert (c["vendor"], c["family"], c["model_id"]) == ("AuthenticAMD", "25", "17")
    assert c["flags"] == ["avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16"]
    assert c["bf16_dot"] is True
    assert describe_cpu(c) == ("AMD EPYC 9R14 96-Core Processor (family 25 model 17; "
                               "avx2 fma avx512f avx512_vnni avx512_bf16)")
    info.write_text(ZEN4.replace(" avx512_bf16", ""))
    assert cpu_identity.__wrapped__(str(info))["bf16_dot"] is False


def test_a_machine_without_cpuinfo_still_has_an_identity(tmp_path):
    c = cpu_identity.__wrapped__(str(tmp_path / "absent"))
    assert c["model"] and c["flags"] == [] and c["bf16_dot"] is False


def test_bfloat16_is_said_to_be_slower_only_where_the_cpu_lacks_its_dot_products(monkeypatch):
    def cpu(bf16: bool):
        return lambda: {"model": "X", "vendor": "", "family": "", "model_id": "",
                        "flags": ["avx2"], "bf16_dot": bf16}

    monkeypatch.setattr(hardware, "cpu_identity", cpu(False))
    note = hardware.bfloat16_note("bfloat16", "cpu")
    assert note and "no bfloat16 dot products" in note and "slower" in note
    assert hardware.bfloat16_note("float32", "cpu") is None
    assert hardware.bfloat16_note("bfloat16", "gpu") is None
    monkeypatch.setattr(hardware, "cpu_identity", cpu(True))
    assert hardware.bfloat16_note("bfloat16", "cpu") is None
