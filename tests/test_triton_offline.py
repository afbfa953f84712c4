"""experiments/triton_offline.py: what it lowers for CUDA on this host (no GPU, no pip triton)."""
import pathlib
import subprocess
import sys

from experiments import triton_offline


def test_lowers_the_chain_with_one_load_per_row_and_the_loop_kernel():
    """The `chain` kernel is N row loads in one dependency chain (the growth the tool measures);
    `fused_loop` is qp/fused.py's loop kernel, `fused_loop_narrow` the same with narrow_cols' column
    masks. Each lowers to one Triton module."""
    mods = triton_offline._lower(triton_offline._specs(["chain", "fused_loop", "fused_loop_narrow"], 5, 6,
                                                       loads=(7, 12)))
    assert sorted(mods) == ["chain_12", "chain_7", "fused_loop", "fused_loop_narrow"]
    assert mods["fused_loop_narrow"][0] != mods["fused_loop"][0]     # its column masks (QPSettings.narrow_cols)
    # row loads: Pallas lowers the output write as a swap, a load (dead) plus the store
    loads = {k: mods[k][0].count("tt.load") - mods[k][0].count("tt.store") for k in ("chain_7", "chain_12")}
    assert loads == {"chain_7": 7, "chain_12": 12}
    assert mods["chain_7"][1] == 1 and mods["fused_loop"][1] == 2   # num_warps: 1; the controller's 2


def test_the_rolled_matvec_emits_one_row_of_loads():
    """rowloop's k × k matvec is one row's k loads in a loop (plus w's k), matvec's every row's."""
    mods = triton_offline._lower(triton_offline._specs(["matvec", "rowloop"], 1, 1, loads=(16,)))
    loads = {k: v[0].count("tt.load") - v[0].count("tt.store") for k, v in mods.items()}
    assert loads == {"matvec_16": 4 + 16, "rowloop_16": 4 + 4}
    assert "scf.for" in mods["rowloop_16"][0] and "scf.for" not in mods["matvec_16"][0]


def test_bad_input_is_a_one_line_error_and_overwrites_nothing(tmp_path):
    root = pathlib.Path(__file__).resolve().parents[1]
    tool = str(root / "experiments" / "triton_offline.py")
    r = subprocess.run([sys.executable, tool, "--kernels", "lanes"], capture_output=True, text=True, cwd=root)
    assert r.returncode == 2
    assert r.stderr.strip() == ("triton_offline: --kernels has 'lanes'; allowed: fused_loop, fused_loop_narrow, "
                                "scale, scale_k, scale_rho, "
                                "chol_top, chol_top_halves, factor_gemms, loop_eq, chain, matvec, rowloop, factor, "
                                "factor_loop")
    (tmp_path / "triton_offline.json").write_text("{}")
    r = subprocess.run([sys.executable, tool, "--out", str(tmp_path)], capture_output=True, text=True, cwd=root)
    assert r.returncode == 2 and (tmp_path / "triton_offline.json").read_text() == "{}"
    assert r.stderr.strip() == (f"triton_offline: --out {tmp_path} already has triton_offline.json; "
                                "pass --force to overwrite it, or another --out")


def test_lower_triton_rejects_a_long_straight_chain(lower_triton):
    """The lowering tests' guard (conftest.TRITON_MEMORY_OPS_MAX) stops a kernel like the removed
    lanes ones: a straight chain of 150 loads (plus the output's swap load and its store)."""
    import pytest

    with pytest.raises(AssertionError, match="Triton module has 152 loads and stores"):
        lower_triton(triton_offline._chain_call(150), [(3, 150, 64)])


def test_fused_loop_from_another_copy_of_fused_py_and_bad_warps(tmp_path):
    """--fused-from lowers the loop kernel from a copy of qp/fused.py (a before/after comparison):
    a copy whose loop kernel differs gives a different module. --warps takes powers of 2 only."""
    root = pathlib.Path(__file__).resolve().parents[1]
    src = (root / "mjx_loco" / "qp" / "fused.py").read_text()
    changed = tmp_path / "fused.py"
    changed.write_text(src.replace("_REFRESH_ROWS = 8", "_REFRESH_ROWS = 16"))
    now = triton_offline._lower(triton_offline._specs(["fused_loop"], 38, 42))["fused_loop"][0]
    other = triton_offline._lower(triton_offline._specs(["fused_loop"], 38, 42, fused_from=str(changed)))
    assert other["fused_loop"][0] != now and "_REFRESH_ROWS = 8" in src
    tool = str(root / "experiments" / "triton_offline.py")
    r = subprocess.run([sys.executable, tool, "--warps", "2,3", "--out", str(tmp_path / "o")], capture_output=True,
                       text=True, cwd=root)
    assert r.returncode == 2
    assert r.stderr.strip() == "triton_offline: --warps='2,3'; must be comma-separated powers of 2"


def test_first_call_refuses_the_offline_only_options(tmp_path):
    """--first-call compiles the tree's kernel at its own settings, so --warps / --matvec /
    --fused-from there would be ignored: a one-line error names them, and nothing is written."""
    root = pathlib.Path(__file__).resolve().parents[1]
    tool = str(root / "experiments" / "triton_offline.py")
    r = subprocess.run([sys.executable, tool, "--first-call", "--warps", "4", "--matvec", "einsum",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=root)
    assert r.returncode == 2 and not (tmp_path / "o").exists()
    assert r.stderr.strip() == ("triton_offline: --first-call with --warps, --matvec; those are offline only "
                                "(drop them or --first-call)")


def test_the_removed_factor_kernels_need_an_old_copy_of_fused_py(tmp_path):
    """`factor` / `factor_loop` (session 13's kernels, removed in session 14) exist only in an old
    qp/fused.py: without a --fused-from copy that defines them, a one-line error says where."""
    root = pathlib.Path(__file__).resolve().parents[1]
    tool = str(root / "experiments" / "triton_offline.py")
    for extra in ([], ["--fused-from", str(root / "mjx_loco" / "qp" / "fused.py")]):
        r = subprocess.run([sys.executable, tool, "--kernels", "factor", "--out", str(tmp_path / "o"), *extra],
                           capture_output=True, text=True, cwd=root)
        assert r.returncode == 2 and not (tmp_path / "o").exists()
        assert r.stderr.strip() == ("triton_offline: --kernels factor needs --fused-from a qp/fused.py with "
                                    "factor_call (`git show cf4c826:mjx_loco/qp/fused.py`)")


def test_the_scale_kernel_and_its_k_mode_need_a_copy_that_has_it(tmp_path):
    """`scale` lowers the tree's scale kernel (one module, the controller's 4 warps); `scale_k`
    (session 30's K mode, not committed) needs a --fused-from copy whose scale_call takes k_rows:
    without one, a one-line error says where, and nothing is written."""
    mods = triton_offline._lower(triton_offline._specs(["scale"], 38, 42))
    assert sorted(mods) == ["scale"] and mods["scale"][1] == 4
    assert "tt.dot" not in mods["scale"][0]          # the committed kernel makes no product of tiles
    root = pathlib.Path(__file__).resolve().parents[1]
    tool = str(root / "experiments" / "triton_offline.py")
    for extra in ([], ["--fused-from", str(root / "mjx_loco" / "qp" / "fused.py")]):
        r = subprocess.run([sys.executable, tool, "--kernels", "scale_k", "--out", str(tmp_path / "o"), *extra],
                           capture_output=True, text=True, cwd=root)
        assert r.returncode == 2 and not (tmp_path / "o").exists()
        assert r.stderr.strip() == ("triton_offline: --kernels scale_k needs --fused-from a qp/fused.py whose "
                                    "scale_call takes k_rows (docs/bench/h200-s30/K_scale_kernel_K0.patch applied)")


def test_lowers_the_factor_gemm_kernels_at_their_warps():
    """`factor_gemms`: qp/fused.py's K0 and Gram kernels and the scale kernel with K0 (k_out), IEEE and
    3xTF32, one module each, at the warps the screen chose (fused._K_WARPS, _GRAM_WARPS,
    _SCALE_K_WARPS); only the 3xTF32 ones ask for TF32x3 dots."""
    from mjx_loco.qp import fused
    mods = triton_offline._lower(triton_offline._specs(["factor_gemms"], 38, 42))
    assert sorted(mods) == ["gram_ieee", "gram_x3", "gramc_ieee", "gramc_x3", "k_ieee", "k_x3", "scalek_ieee",
                            "scalek_x3"]
    for name, (text, warps) in mods.items():
        kind, prec = name.split("_")
        assert warps == {"k": fused._K_WARPS, "gram": fused._GRAM_WARPS, "gramc": fused._GRAM_WARPS,
                         "scalek": fused._SCALE_K_WARPS}[kind][prec]
        assert ("tf32x3" in text) == (prec == "x3"), name


def test_lowers_the_halves_kernels():
    """`chol_top_halves`: kernels A and B making the halves (QPSettings.factor_halves), with IEEE and
    with 3xTF32 products: four modules, kernel A's two forms different, and kernel B's with σ's row
    as one more input than chol_top's kernel B."""
    mods = triton_offline._lower(triton_offline._specs(["chol_top_halves", "chol_top"], 38, 42))
    assert sorted(mods) == ["chol_top_a", "chol_top_a_halves", "chol_top_a_halves_x3", "chol_top_b",
                            "chol_top_b_halves", "chol_top_b_halves_x3"]
    assert mods["chol_top_a_halves"][0] != mods["chol_top_a_halves_x3"][0]
    args = lambda t: next(ln for ln in t.splitlines() if "tt.func" in ln).count("!tt.ptr")   # noqa: E731
    assert args(mods["chol_top_b_halves"][0]) == args(mods["chol_top_b"][0]) + 1
