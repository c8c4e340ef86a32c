"""The numerics context that evaluation records: stable for one process, changed by what changes kernels."""

from el3dd_core.numerics import numerics_context


def test_context_id_is_stable_and_names_what_changes_the_arithmetic(monkeypatch):
    for k in ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "ONEDNN_MAX_CPU_ISA"):
        monkeypatch.delenv(k, raising=False)
    a, b = numerics_context("cpu", 1), numerics_context("cpu", 1)
    assert a == b and len(a["id"]) == 8 and "kernel_variables" not in a
    assert a["threads"] == 1 and a["cpu_capability"] and a["torch"]
    assert numerics_context("cpu", 2)["id"] != a["id"]  # the order of a worker's sums
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    c = numerics_context("cpu", 1)
    assert c["id"] != a["id"] and c["kernel_variables"] == {"ONEDNN_MAX_CPU_ISA": "AVX2"}
