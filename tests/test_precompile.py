"""envs_mjx.precompile: a module loaded on the CPU is compiled for a GPU arch (CUBIN and PTX) into
Warp's kernel cache, next to where a GPU run of the same module looks; `--scenes libero` takes
LIBERO's suites and tasks; bad input exits 2."""

import os

import pytest
import warp as wp

from envs_mjx import precompile


@wp.kernel(module="unique")
def _double(a: wp.array(dtype=float)):
    i = wp.tid()
    a[i] = 2.0 * a[i]


def test_a_cpu_loaded_module_is_compiled_for_the_gpu():
    a = wp.full(4, 1.5, dtype=float, device="cpu")
    wp.launch(_double, dim=4, inputs=[a], device="cpu")
    assert a.numpy().tolist() == [3.0] * 4
    module = _double.module
    assert module in precompile.loaded_modules()
    files = precompile.compile_for_gpu([module], arch=90)
    names = [os.path.basename(f) for f in files]
    ident = module.get_module_identifier(module.options["block_dim"])  # the CUDA variant's cache key
    assert names == [f"{ident}.sm90.cubin", f"{ident}.sm75.ptx"]
    for f in files:
        assert os.path.getsize(f) > 0
        assert os.path.basename(os.path.dirname(f)) == ident
    assert precompile.compile_for_gpu([module], arch=90) == files  # cached: the same files, not rebuilt
    assert precompile.compile_for_gpu([module], arch=90, formats=("ptx",)) == files[1:]


def test_a_launch_block_size_gets_its_own_variant():
    """On a GPU a launch's block_dim picks another cache key; the CPU runs it with a block of 1, so
    the recorder keeps what was asked and that variant is compiled as well."""
    a = wp.zeros(8, dtype=float, device="cpu")
    with precompile.LaunchBlockDims() as launched:
        wp.launch(_double, dim=8, inputs=[a], device="cpu", block_dim=64)
    module = _double.module
    assert wp.launch.__name__ == "launch" and launched.by_module[module.name] == {64}
    default = module.options["block_dim"]
    files = [os.path.basename(f) for f in precompile.compile_for_gpu([module], 90, launched.by_module)]
    ident, ident64 = module.get_module_identifier(default), module.get_module_identifier(64)
    assert ident != ident64
    assert files == [f"{ident}.sm90.cubin", f"{ident}.sm75.ptx", f"{ident64}.sm90.cubin", f"{ident64}.sm75.ptx"]
    assert module.options["block_dim"] == default  # restored


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--suites", "libero_nowhere"], "unknown suite"),
        (["--suites", "libero_object", "--tasks", "12"], "tasks 0..9"),
        (["--arch", "9"], "compute capability"),
        (["--res", "big"], "comma-separated integers"),
        (["--format", "fatbin"], "invalid choice"),
        (["--scenes", "sideways"], "invalid choice"),
        (["--suites", "libero_goal"], "--scenes libero"),  # the stand-in has no LIBERO-Goal
        (["--scenes", "libero", "--suites", "libero_10"], "LiberoEnv builds libero_object, libero_spatial"),
        pytest.param(["--scenes", "libero", "--tasks", "12"], "tasks 0..9", marks=pytest.mark.needs_assets),
        pytest.param(["--scenes", "libero", "--tasks", "pick_up_it"], "no task", marks=pytest.mark.needs_assets),
    ],
)
def test_bad_input_exits_2_and_says_what_to_change(argv, says, capsys):
    assert precompile.main(argv) == 2
    assert says in capsys.readouterr().err


def test_libero_scenes_without_assets_exit_2_saying_what_to_fetch(monkeypatch, capsys):
    from envs_mjx import replay

    monkeypatch.setattr(replay, "assets_available", lambda: False)
    assert precompile.main(["--scenes", "libero"]) == 2
    assert "python -m envs_mjx.libero_data --assets" in capsys.readouterr().err


@pytest.mark.needs_assets
def test_libero_tasks_are_indices_or_stems_in_liberos_order():
    assert precompile.task_list("libero", "libero_goal", None) == list(range(10))
    stem = "pick_up_the_ketchup_and_place_it_in_the_basket"  # LIBERO-Object task 4
    assert precompile.task_list("libero", "libero_object", f"0,{stem}") == [0, 4]
    assert precompile.task_list("primitive", "libero_object", "0,3") == [0, 3]
