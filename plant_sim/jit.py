"""numba's ``njit`` when numba is installed, else the same functions as plain Python (slowly):
the plant's kernels are written once for both."""
try:
    from numba import njit
except ImportError:
    def njit(*args, **kwargs):
        if args and callable(args[0]):
            return args[0]
        return lambda f: f

__all__ = ["njit"]
