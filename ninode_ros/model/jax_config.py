"""JAX settings every ninode_ros entry point uses: float64 everywhere, synchronous CPU dispatch.

Call `configure_jax()` before the first JAX computation (entry points and the test suite do).
float64 is what makes the certificate tests meaningful and replay bit-exact; synchronous dispatch halves the wall
time of a small jitted call with numpy in and out (measured ~90 us against ~170 us).
"""
import jax


def configure_jax() -> None:
    jax.config.update('jax_enable_x64', True)
    jax.config.update('jax_cpu_enable_async_dispatch', False)


def require_float64(what: str) -> None:
    """RuntimeError naming `what` unless configure_jax() (float64) is in effect: in float32 a controller's weights
    round, and its content hash would not match (a misleading "the file was changed")."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(f'{what}: JAX is in float32; call ninode_ros.model.jax_config.configure_jax() first '
                           '(controllers are float64)')


def use_compilation_cache(folder) -> None:
    """Keep compiled XLA programs in `folder` (JAX's persistent cache) and reuse them in any later process with
    the same programs: a sweep's workers compile each training step once between them (a one-trial run measured 34 s
    with an empty cache, 14 s with a warm one). Results are unchanged: the cache only skips compiling the same
    program. Use one folder per host (compiled code is for this machine's CPU)."""
    jax.config.update('jax_compilation_cache_dir', str(folder))
    jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.5)
