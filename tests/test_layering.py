"""The store, the tools and the model registry import without torch: only building a model may need it."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

TORCH_FREE_MODULES = (
    "vprdb.store",
    "vprdb.utility",
    "vprdb.sequence",
    "vprdb.scoring",
    "vprdb.types",
    "vprdb.overlays",
    "vprdb.render",
    "vprdb.models",
)

# Installed before anything else is imported, so an import of torch anywhere below `module` fails loudly
# (with the import chain in the traceback) instead of silently loading it.
PROGRAM = textwrap.dedent(
    """
    import importlib, importlib.abc, sys

    class NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError(f"torch is unimportable here (asked for {name!r})")
            return None

    sys.meta_path.insert(0, NoTorch())
    importlib.import_module(sys.argv[1])
    assert "torch" not in sys.modules, sorted(m for m in sys.modules if m.split(".")[0] == "torch")
    """
)


@pytest.mark.parametrize("module", TORCH_FREE_MODULES)
def test_module_imports_without_torch(module):
    proc = subprocess.run(
        [sys.executable, "-c", PROGRAM, module], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert proc.returncode == 0, f"{module} needs torch:\n{proc.stderr}"


def test_the_guard_blocks_torch():
    proc = subprocess.run(
        [sys.executable, "-c", PROGRAM, "torch.nn"], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert proc.returncode != 0 and "torch is unimportable here" in proc.stderr
