"""The manipulation tasks of SoftMAC (paper §V-D, eq. 12): trajectory optimisation with optax.

Each task is a :class:`~softmac_jax.tasks.base.Task` subclass (a coupled scene,
an action parameterisation, a loss, a default optimiser and a self-made target)
in its own module, registered here by name::

    from softmac_jax import tasks
    task = tasks.make("squeeze", scale="small")
    target = task.target()                      # built once, cached on disk
    params = task.init_params()
    opt = task.optimizer(); opt_state = opt.init(params)
    loss, grads = task.value_and_grad(params, target)
    params, opt_state = task.update(params, opt_state, grads)

``softmac run TASK`` (``softmac_jax.tasks.runner``) drives this loop with
logging, checkpoints and resume.

Registered tasks (scales ``tiny``, ``small``, ``paper``):

  squeeze  two-finger prismatic gripper squeezes plasticine (rigid → MPM)
  pour     free 6-DoF glass driven by wrenches pours liquid into a bowl (rigid → MPM)
  pour_franka  Panda arm (7 joint servo targets, SGD) holding a free bottle by contact pours
           liquid into a tank (rigid → MPM)
  door     elastic soft gripper pulls a hinged door to 45° (MPM → rigid)
  taco     two rim points of a cloth tortilla fold it over plastic fillings (cloth → MPM)
  towel    elastic soft gripper pushes a hanging towel into a rotated pose (MPM → cloth)
"""

from __future__ import annotations

from softmac_jax.tasks import losses  # noqa: F401
from softmac_jax.tasks.base import SCALES, Task, TaskConfig  # noqa: F401
from softmac_jax.tasks.door import Door
from softmac_jax.tasks.pour import Pour
from softmac_jax.tasks.pour_franka import PourFranka
from softmac_jax.tasks.squeeze import Squeeze
from softmac_jax.tasks.taco import Taco
from softmac_jax.tasks.towel import Towel

#: Task classes by name, in the order of the paper's Fig. 7 that is implemented.
REGISTRY = {cls.name: cls for cls in (Pour, PourFranka, Squeeze, Taco, Door, Towel)}


def names() -> tuple:
    """The registered task names."""
    return tuple(REGISTRY)


def get(name: str) -> type:
    """The task class called ``name``.

    Raises:
      ValueError: unknown name (the message lists the registered ones).
    """
    if name not in REGISTRY:
        raise ValueError(f"unknown task {name!r}; available: {', '.join(REGISTRY)}")
    return REGISTRY[name]


def make(name: str, scale: str = "small", *, seed: int = 0, dtype=None) -> Task:
    """An instance of task ``name`` at ``scale`` (see :class:`~softmac_jax.tasks.base.Task`)."""
    return get(name)(scale, seed=seed, dtype=dtype)


__all__ = ["REGISTRY", "SCALES", "Task", "TaskConfig", "names", "get", "make", "losses"]
