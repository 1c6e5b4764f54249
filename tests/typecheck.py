"""jaxtyping shape checks for the test suite: the typechecker of the import hook, and `install()`.

`install()` puts jaxtyping's import hook on `sys.meta_path`: every module of `jaxapic` imported
after it gets `@jaxtyped(typechecker=typechecker)` on each function and dataclass, so each call
checks its arguments and return value against the annotations, shapes included (a dimension name
such as "n" or "d" must have one size throughout a call). Under `jax.jit` the checks run once, at
trace time, on the tracers' shapes and dtypes. It must run before anything imports `jaxapic`
(tests/suite.py calls it first); modules imported earlier are not checked.

`JAXAPIC_TYPECHECK=0` turns the hook off (to time the suite without it, or to debug).
"""

import os

import jaxtyping
from beartype import BeartypeConf, beartype

# is_pep484_tower: an int passes where a float is annotated, a float or int where a complex is
typechecker = beartype(conf=BeartypeConf(is_pep484_tower=True))

_hook = None


def enabled() -> bool:
    """Whether the hook is wanted (not `JAXAPIC_TYPECHECK=0`)."""
    return os.environ.get("JAXAPIC_TYPECHECK", "1") != "0"


def install():
    """Install the import hook for `jaxapic` (once; a no-op with `JAXAPIC_TYPECHECK=0`). Returns the
    hook, or None when it is off. The typechecker is found as `typecheck.typechecker`, so this
    folder (tests/) must be on sys.path, as pytest puts it for conftest.py."""
    global _hook
    if _hook is None and enabled():
        _hook = jaxtyping.install_import_hook("jaxapic", "typecheck.typechecker")
    return _hook
