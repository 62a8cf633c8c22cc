"""JAX settings every ninode_ros entry point uses: float64 everywhere, synchronous CPU dispatch, single-threaded Eigen.

Call `configure_jax()` before the first JAX computation (entry points and the test suite do).
float64 is what makes the certificate tests meaningful and replay bit-exact; synchronous dispatch halves the wall
time of a small jitted call with numpy in and out (measured ~90 us against ~170 us).

XLA's CPU runtime can wedge in its multi-threaded Eigen pool on vmapped graphs (seen here once: the vmapped
closed-loop Jacobians of 50 random NINODEs waited forever in BlockUntilReady, 0 % CPU; the same hang and the same
workaround are reported in PyAutoLabs/PyAutoFit#1528). `--xla_cpu_multi_thread_eigen=false` is therefore added to
XLA_FLAGS unless the caller's XLA_FLAGS already sets it; it takes effect only if no JAX backend has started yet.
"""
import os

import jax

EIGEN_FLAG = '--xla_cpu_multi_thread_eigen'


def configure_jax() -> None:
    flags = os.environ.get('XLA_FLAGS', '')
    if EIGEN_FLAG not in flags:
        os.environ['XLA_FLAGS'] = f'{flags} {EIGEN_FLAG}=false'.strip()
    jax.config.update('jax_enable_x64', True)
    jax.config.update('jax_cpu_enable_async_dispatch', False)
