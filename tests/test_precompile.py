"""envs_mjx.precompile: a module loaded on the CPU is compiled for a GPU arch (CUBIN and PTX) into
Warp's kernel cache, next to where a GPU run of the same module looks; bad input exits 2."""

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


@pytest.mark.parametrize("argv, says", [
    (["--suites", "libero_nowhere"], "unknown suite"),
    (["--suites", "libero_object", "--tasks", "12"], "tasks 0..9"),
    (["--arch", "9"], "compute capability"),
    (["--res", "big"], "comma-separated integers"),
])
def test_bad_input_exits_2_and_says_what_to_change(argv, says, capsys):
    with pytest.raises(SystemExit) as e:
        precompile.main(argv)
    assert e.value.code == 2
    assert says in capsys.readouterr().err
