"""JAX settings every ninode_ros entry point uses: float64 everywhere, synchronous CPU dispatch.

Call `configure_jax()` before the first JAX computation (entry points and the test suite do).
float64 is what makes the certificate tests meaningful and replay bit-exact; synchronous dispatch halves the wall
time of a small jitted call with numpy in and out (measured ~90 us against ~170 us).
"""
import jax


def configure_jax() -> None:
    jax.config.update('jax_enable_x64', True)
    jax.config.update('jax_cpu_enable_async_dispatch', False)
