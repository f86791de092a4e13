"""Simulators of bodies with controllers: the face of `mjxevo.sim`, which only re-exports.

The rooms:

- `interface`: the backend contract (`Backend`, `Submitted`, `split_results`), `SimSettings`,
  the backends' names and what this machine offers them;
- `backends`: the simulators, one room each: MuJoCo C (`backends.cpu`), MJX
  (`backends.mjx_backend`), MuJoCo Warp (`backends.warp_backend`, `backends.warp_program`),
  the hybrid of the two (`backends.hybrid`), and the template backend MJX and MuJoCo Warp share
  (`backends.template_backend`); `make_backend` builds one by name;
- `templates`: the template machinery MJX and MuJoCo Warp write many bodies into;
- `calibrate`: timing this machine's backends on a run's own bodies (for ``auto`` and the
  hybrid split).

Which backend a run or a study uses, which runs share one backend and template world, and the
building of them: `mjxevo.run.backends`.
"""

from __future__ import annotations

from mjxevo.sim.backends import make_backend  # noqa: F401
from mjxevo.sim.backends.cpu import MujocoBackend  # noqa: F401
from mjxevo.sim.backends.template_backend import MjxBackend, TemplateBackend, WarpBackend, bucket_sizes  # noqa: F401
from mjxevo.sim.interface import (  # noqa: F401
    BACKENDS,
    NO_GPU_REASON,
    TEMPLATE_BACKENDS,
    Backend,
    SimSettings,
    Submitted,
    accelerator_present,
    resolve_backend,
    split_results,
    warp_installed,
)
