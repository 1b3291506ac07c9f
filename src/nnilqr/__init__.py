"""nnilqr: learned neural-network vehicle dynamics and iLQR model-predictive tracking.

The control path runs in float64 (see docs/design.md, "Engine and dependencies"). Importing the
package asks JAX for 64-bit mode without importing JAX itself (so the command line answers
``--help`` at once): through ``JAX_ENABLE_X64`` when JAX is not loaded yet, through its config
when it is.
"""

from __future__ import annotations

import os
import sys

if "jax" in sys.modules:
    sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    os.environ.setdefault("JAX_ENABLE_X64", "1")

__version__ = "0.1.0"

__all__ = ["__version__"]
