"""The NINODE controller (docs/model.md §3.1, §3.5, §3.9, §3.8): a negative imaginary neural ODE with a stability
certificate.

    x2' = [J2(x2, z) - R2(x2, z)] grad_x2 Phi(x2, q),   Phi(x2, q) = H2(x2) - q^T C2(x2),   y2 = C2(x2)

* H2(x2) = 1/2 |G(x2)|^2 with G = s (B_G - B_G(0)), B_G a BiLipNet certified (gamma0, tau_g gamma0)      (PLNet)
* C2(x2) = first n rows of s (B_C - B_C(0)), B_C a BiLipNet certified (mu_hi0 / tau_c, mu_hi0)
  with mu_hi0 = rho sqrt(eta_design) gamma0, and s = exp(log_scale) a learnable common scale (docs/model.md §3.9)
* J2 = U - U^T (U strictly upper triangular), R2 = L L^T + eps I (L lower triangular), the entries of U and L being
  j_bound tanh(.) and r_bound tanh(.) of one MLP of (x2, z): bounded, so a fixed-rate step stays well inside its
  stability region.

Guarantees for every weight value: G(0) = 0 and C2(0) = 0 exactly, J2 skew, R2 >= eps I, gamma = s gamma0 and
mu_hi = s mu_hi0 are certified bounds, so mu_hi / (sqrt(eta) gamma) = rho sqrt(eta_design / eta), which is < 1 on every
plant with eta >= rho^2 eta_design (Theorem 2: the closed loop is globally asymptotically stable).

Stiffness-scaled variant (docs/model.md §5, not in the paper; what `ninode init`/`train` make by default): with a
design stiffness K_c (config `design_stiffness`, n x n, symmetric positive definite) the output is
C2(x2) = K_c^{1/2} [first n rows of s (B_C - B_C(0))](x2), and the certificate compares against
eta_S = lambda_min(K_c^{-1/2} K K_c^{-1/2}) of the plant's stiffness matrix K (V >= q^T K q / 2,
q^T grad V >= q^T K q) in place of eta: mu_hi < sqrt(eta_S) gamma. With K_c = K (eta_S = 1) the force bound grows
in the stiff directions instead of being capped everywhere by the softest mode.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ninode_ros.model import bilipnet, mlp, plnet
from ninode_ros.model.bilipnet import BiLipConfig
from ninode_ros.model.integrators import discrete_gradient_step, rk4_step
from ninode_ros.model.mlp import MLPConfig
from ninode_ros.model.monlipnet import activation_function

INTEGRATORS = ('rk4', 'discrete_gradient')
# The weights that enter the network through exp (s = exp(log_scale)): certificate.unusable_weight bounds them tighter.
EXPONENT_WEIGHTS = ('log_scale',)
# The config entry of the stiffness-scaled variant designed for the plant at hand (its K as K_c): what
# `--stiffness-scaled` adds to a NINODE config (controllers.make_config resolves 'plant').
STIFFNESS_SCALED = {'design_stiffness': 'plant'}


def extra_input(z, z_dim: int, kind: str):
    """z as an array of shape (z_dim,), or None when the controller takes no extra input (z_dim = 0)."""
    if z_dim == 0:
        if z is not None and jnp.size(z) != 0:
            raise ValueError(f'{kind}: got an extra input z of shape {jnp.shape(z)} but the controller has z_dim = 0')
        return None
    if z is None or jnp.shape(z) != (z_dim,):
        raise ValueError(f'{kind}: the extra input z must have shape ({z_dim},), got '
                         f'{None if z is None else jnp.shape(z)}')
    return z


def check_integrator(integrator: str, kind: str, allowed=INTEGRATORS) -> None:
    if integrator not in allowed:
        raise ValueError(f'{kind} config: integrator = {integrator!r}; allowed: {list(allowed)}')


MAX_DG_ITERATIONS = 200      # fixed-point sweeps per step of the discrete-gradient integrator (the default is 12)
MAX_SUBSTEPS = 64            # RK4 substeps per controller step (NinodeConfig.substeps)


@dataclasses.dataclass(frozen=True)
class NinodeConfig:
    """Everything that fixes the NINODE's structure and certified bounds (the weights are separate).

    n: plant inputs/outputs; m >= n: controller state size; eta_design: the plant constant the bounds were designed
    for; rho in (0, 1): design ratio mu_hi / (sqrt(eta_design) gamma); widths/depth/activation: both BiLipNets;
    gamma0, tau_g: B_G bounds (gamma0, tau_g gamma0); tau_c: B_C bounds (mu_hi0 / tau_c, mu_hi0); jr_hidden: the J/R
    MLP's hidden widths; eps: R2 floor; j_bound, r_bound: bounds on the entries of U and L; z_dim: extra input size;
    integrator: 'rk4' or 'discrete_gradient'; dg_iterations: fixed-point sweeps of the discrete-gradient step.
    jr_rank: 0 for the paper's J/R MLP (m^2 outputs); r in 1..m for factors of rank r (3 m r outputs, for large m:
    see structure_matrices).
    substeps: RK4 steps per controller step (each h / substeps, q held; 'rk4' only). The certificate is about the
    continuous-time controller; one RK4 step of h = 2 ms can be unstable on the controller's fast states in a large
    transient (a 100-mass chain's NINODE diverged so), and a few substeps follow the continuous dynamics. Training,
    the node and replay all step through `step`, so they agree; the node's tick costs about substeps times more.
    design_stiffness: K_c row-major (n * n values) for the stiffness-scaled variant (docs/model.md §5), empty for the
    paper's version; with it, eta_design is the design value of eta_S = lambda_min(K_c^-1/2 K K_c^-1/2) (1 when K_c is
    the plant's K).
    """

    n: int
    eta_design: float
    m: int = 6
    rho: float = 0.9
    widths: tuple[int, ...] = (16, 16)
    depth: int = 1
    activation: str = 'tanh'
    gamma0: float = 1.0
    tau_g: float = 4.0
    tau_c: float = 4.0
    jr_hidden: tuple[int, ...] = (32, 32)
    eps: float = 1e-2
    j_bound: float = 0.5
    r_bound: float = 0.5
    z_dim: int = 0
    integrator: str = 'rk4'
    dg_iterations: int = 12
    design_stiffness: tuple[float, ...] = ()
    jr_rank: int = dataclasses.field(default=0, metadata={'omitted_at_default': True})
    substeps: int = dataclasses.field(default=1, metadata={'omitted_at_default': True})

    def __post_init__(self):
        if self.n < 1:
            raise ValueError(f'ninode config: n = {self.n} must be >= 1')
        if self.m < self.n:
            raise ValueError(f'ninode config: m = {self.m} must be >= n = {self.n} (C2 takes the first n rows)')
        if not (math.isfinite(self.eta_design) and self.eta_design > 0):
            raise ValueError(f'ninode config: eta_design = {self.eta_design} must be positive and finite')
        if not (0.0 < self.rho < 1.0):
            raise ValueError(f'ninode config: rho = {self.rho} must be in (0, 1) (the certificate needs rho < 1)')
        for name in ('gamma0', 'eps', 'j_bound', 'r_bound'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'ninode config: {name} = {value} must be positive and finite')
        for name in ('tau_g', 'tau_c'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 1):
                raise ValueError(f'ninode config: {name} = {value} must be > 1 (ratio of upper to lower bound)')
        if self.z_dim < 0:
            raise ValueError(f'ninode config: z_dim = {self.z_dim} must be >= 0')
        if not 0 <= self.jr_rank <= self.m:
            raise ValueError(f'ninode config: jr_rank = {self.jr_rank} must be 0 (full) or in 1..m = {self.m}')
        if not 1 <= self.substeps <= MAX_SUBSTEPS:
            raise ValueError(f'ninode config: substeps = {self.substeps} must be in 1..{MAX_SUBSTEPS}')
        if self.substeps > 1 and self.integrator != 'rk4':
            raise ValueError(f'ninode config: substeps = {self.substeps} needs integrator rk4 (the discrete-gradient '
                             'step is dissipative at any h)')
        if not 1 <= self.dg_iterations <= MAX_DG_ITERATIONS:
            raise ValueError(f'ninode config: dg_iterations = {self.dg_iterations} must be in 1..{MAX_DG_ITERATIONS}')
        check_integrator(self.integrator, 'ninode')
        activation_function(self.activation)
        self.g_config(), self.c_config(), self.jr_config()   # validate the sub-network shapes
        if self.design_stiffness:
            check_stiffness(self.design_stiffness, self.n, 'ninode config: design_stiffness')

    @property
    def stiffness_scaled(self) -> bool:
        return bool(self.design_stiffness)

    @functools.cached_property
    def output_matrix(self) -> np.ndarray | None:
        """K_c^{1/2} (symmetric square root) for the stiffness-scaled variant, None for the paper's version."""
        if not self.design_stiffness:
            return None
        values, vectors = np.linalg.eigh(np.asarray(self.design_stiffness).reshape(self.n, self.n))
        return (vectors * np.sqrt(values)) @ vectors.T

    @property
    def mu_hi0(self) -> float:
        return self.rho * math.sqrt(self.eta_design) * self.gamma0

    def g_config(self) -> BiLipConfig:
        return BiLipConfig(self.m, self.widths, self.depth, self.gamma0, self.tau_g * self.gamma0, self.activation)

    def c_config(self) -> BiLipConfig:
        return BiLipConfig(self.m, self.widths, self.depth, self.mu_hi0 / self.tau_c, self.mu_hi0, self.activation)

    def jr_config(self) -> MLPConfig:
        """One MLP for both: m^2 outputs as an m x m matrix, whose strictly upper part gives U (J2 = U - U^T) and the
        rest L (R2 = L L^T + eps I); with jr_rank = r, 3 m r outputs as three m x r factors A, B, L."""
        outputs = self.m * self.m if self.jr_rank == 0 else 3 * self.m * self.jr_rank
        return MLPConfig(self.m + self.z_dim, self.jr_hidden, outputs, 'tanh')

    @property
    def state_dim(self) -> int:
        return self.m


def check_stiffness(stiffness, n: int, where: str) -> np.ndarray:
    """stiffness (n * n values or an n x n array) as a symmetric positive definite n x n array; ValueError otherwise."""
    matrix = np.asarray(stiffness, dtype=float)
    if matrix.size != n * n:
        raise ValueError(f'{where}: {matrix.size} values, an n x n = {n} x {n} matrix needs {n * n}')
    matrix = matrix.reshape(n, n)
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f'{where}: not finite')
    if not np.allclose(matrix, matrix.T, rtol=1e-12, atol=0.0):
        raise ValueError(f'{where}: not symmetric')
    smallest = float(np.linalg.eigvalsh(matrix)[0])
    if not smallest > 0:
        raise ValueError(f'{where}: not positive definite (smallest eigenvalue {smallest:.6g})')
    return matrix


def scaled_plant_constant(design_stiffness, stiffness) -> float:
    """eta_S = lambda_min(K_c^{-1/2} K K_c^{-1/2}): the largest c with K >= c K_c (both n x n, positive definite)."""
    design = np.asarray(design_stiffness, dtype=float)
    n = int(round(math.sqrt(design.size)))
    design = check_stiffness(design, n, 'design stiffness')
    plant = check_stiffness(stiffness, n, 'plant stiffness')
    inverse_root = np.linalg.inv(np.linalg.cholesky(design))      # L^-1 with K_c = L L^T
    return float(np.linalg.eigvalsh(inverse_root @ plant @ inverse_root.T)[0])


def init(key, config: NinodeConfig) -> dict:
    """Random weights: `g` (B_G), `c` (B_C), `jr` (the J/R MLP) and `log_scale` = 0 (s = 1)."""
    key_g, key_c, key_jr = jax.random.split(key, 3)
    return {'g': bilipnet.init_bilipnet(key_g, config.g_config()),
            'c': bilipnet.init_bilipnet(key_c, config.c_config()),
            'jr': mlp.init_mlp(key_jr, config.jr_config()),
            'log_scale': jnp.zeros(())}


def explicit_weights(config: NinodeConfig, weights: dict) -> dict:
    """Both BiLipNets' explicit weights and the scale s, computed once per step.

    B_G and B_C have the same shapes and their explicit weights do not depend on the bounds, so both are computed in
    one batched (vmapped) pass: half the operations of two separate passes."""
    both = jax.tree_util.tree_map(lambda g, c: jnp.stack([g, c]), weights['g'], weights['c'])
    explicit = jax.vmap(lambda w: bilipnet.explicit_weights(config.g_config(), w))(both)
    return {'g': jax.tree_util.tree_map(lambda a: a[0], explicit),
            'c': jax.tree_util.tree_map(lambda a: a[1], explicit),
            'jr': weights['jr'], 'scale': jnp.exp(weights['log_scale'])}


def storage(config: NinodeConfig, explicit: dict, x2):
    """H2(x2) = 1/2 |G(x2)|^2 >= 1/2 gamma^2 |x2|^2, H2(0) = 0. (explicit = explicit_weights(config, weights))"""
    return explicit['scale'] ** 2 * plnet.apply_explicit(config.g_config(), explicit['g'], x2)


def output(config: NinodeConfig, explicit: dict, x2):
    """y2 = C2(x2) = first n rows of s (B_C(x2) - B_C(0)) (C_bar2), left-multiplied by K_c^{1/2} in the
    stiffness-scaled variant: |C_bar2(x2)| <= mu_hi |x2| and C2(0) = 0."""
    c_bar = explicit['scale'] * bilipnet.centered_explicit(config.c_config(), explicit['c'], x2)[:config.n]
    return c_bar if config.output_matrix is None else jnp.asarray(config.output_matrix) @ c_bar


def potential(config: NinodeConfig, explicit: dict, x2, q):
    """Phi(x2, q) = H2(x2) - q^T C2(x2); grad_x2 Phi = grad H2 - J_C2^T q."""
    return storage(config, explicit, x2) - q @ output(config, explicit, x2)


def default_jr_rank(m: int) -> int:
    """The jr_rank `ninode init` gives a controller of state size m: full (0, the paper's) up to m = 16, rank 4
    above, where m^2 outputs would dominate the weights (m = 200: 1.3 M of them) and the parameter file."""
    return 0 if m <= 16 else 4


def _jr_outputs(config: NinodeConfig, explicit: dict, x2, z):
    """tanh of the J/R MLP's outputs at (x2, z): m^2 of them, or 3 m k for jr_rank k."""
    z = extra_input(z, config.z_dim, 'ninode')
    features = x2 if z is None else jnp.concatenate([x2, z])
    return jnp.tanh(mlp.apply(config.jr_config(), explicit['jr'], features))


def _low_rank_factors(config: NinodeConfig, raw):
    """(A, B, L), each m x k, from the 3 m k outputs of a jr_rank = k MLP: J2 = A B^T - B A^T, R2 = L L^T + eps I."""
    m, rank = config.m, config.jr_rank
    factor = math.sqrt(config.j_bound / (2 * rank))
    a, b, lower = raw.reshape(3, m, rank)
    return factor * a, factor * b, config.r_bound * lower


def structure_matrices(config: NinodeConfig, explicit: dict, x2, z=None):
    """(J2, R2) at (x2, z): J2 = -J2^T exactly, R2 = R2^T >= eps I, entries bounded by j_bound and k r_bound^2 + eps
    (k = m, or jr_rank). Full rank (jr_rank 0): U, L from the m x m output. Rank k: J2 = A B^T - B A^T with the
    entries of A and B bounded by sqrt(j_bound / 2k), R2 = L L^T + eps I with L m x k (docs/model.md §3.8)."""
    m = config.m
    raw = _jr_outputs(config, explicit, x2, z)
    if config.jr_rank == 0:
        raw = raw.reshape(m, m)
        upper = jnp.triu(config.j_bound * raw, 1)   # the m(m-1)/2 entries above the diagonal
        lower = jnp.tril(config.r_bound * raw)      # the m(m+1)/2 entries on and below it
        return upper - upper.T, lower @ lower.T + config.eps * jnp.eye(m)
    a, b, lower = _low_rank_factors(config, raw)
    product = a @ b.T
    rows, columns = np.triu_indices(m, 1)
    # The entries above the diagonal once, scattered with both signs: XLA fuses A B^T - B A^T into multiply-adds that
    # round differently on the two sides of the diagonal, and J2 would be skew only to rounding.
    above = product[rows, columns] - product[columns, rows]
    j2 = jnp.zeros((m, m)).at[rows, columns].set(above).at[columns, rows].set(-above)
    return j2, lower @ lower.T + config.eps * jnp.eye(m)


def structure_times(config: NinodeConfig, explicit: dict, x2, vector, z=None):
    """[J2 - R2](x2, z) @ vector, what the vector field needs. For jr_rank k it never forms J2 or R2: A (B^T v) -
    B (A^T v) - L (L^T v) - eps v costs O(m k), not O(m^2); equal to structure_matrices' product to rounding, and
    v^T [J2 - R2] v <= -eps |v|^2 holds as for the matrices (its J2 part is (A^T v).(B^T v) - (B^T v).(A^T v))."""
    if config.jr_rank == 0:
        j2, r2 = structure_matrices(config, explicit, x2, z)
        return (j2 - r2) @ vector
    a, b, lower = _low_rank_factors(config, _jr_outputs(config, explicit, x2, z))
    return a @ (b.T @ vector) - b @ (a.T @ vector) - lower @ (lower.T @ vector) - config.eps * vector


def vector_field(config: NinodeConfig, explicit: dict, x2, q, z=None):
    """x2' = [J2 - R2](x2, z) grad_x2 Phi(x2, q) (continuous time)."""
    return structure_times(config, explicit, x2, jax.grad(potential, argnums=2)(config, explicit, x2, q), z)


def step(config: NinodeConfig, explicit: dict, x2, q, z, h):
    """Advance x2 over h with q (and z) held, by the configured integrator; returns (x2_next, C2(x2_next)).

    'rk4': config.substeps classic RK4 steps of h / substeps (one when substeps = 1).
    'discrete_gradient': J2, R2 at the midpoint; Phi(x2_next, q) - Phi(x2, q) = -h g^T R2 g <= 0 to solver tolerance.
    """
    if config.integrator == 'rk4':
        def field(x):
            return vector_field(config, explicit, x, q, z)

        if config.substeps == 1:
            x2_next = rk4_step(field, x2, h)
        else:
            x2_next = jax.lax.fori_loop(0, config.substeps, lambda _, x: rk4_step(field, x, h / config.substeps), x2)
    else:
        def structure(x):
            j2, r2 = structure_matrices(config, explicit, x, z)
            return j2 - r2

        x2_next = discrete_gradient_step(lambda x: potential(config, explicit, x, q), structure, x2, h,
                                         config.dg_iterations)
    return x2_next, output(config, explicit, x2_next)


def certified_bounds(config: NinodeConfig, weights: dict) -> tuple[float, float]:
    """(gamma, mu_hi): G is gamma-inverse-Lipschitz, C_bar2 is mu_hi-Lipschitz; both the BiLipNets' certified bounds
    (from the configuration) times the learned scale s."""
    scale = math.exp(float(weights['log_scale']))
    return (scale * bilipnet.bilipnet_bounds(config.g_config())[0],
            scale * bilipnet.bilipnet_bounds(config.c_config())[1])
