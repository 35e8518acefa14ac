"""Error types. Every public entry point checks its input and raises one of these with a message
that names the array, index or triangle at fault, instead of returning NaN or failing deep in JAX."""


class InputError(ValueError):
    """Bad input: wrong shape, non-finite value, index out of range, degenerate geometry..."""


class SolverError(RuntimeError):
    """An iterative solve did not converge (the message gives the result code and residual)."""
