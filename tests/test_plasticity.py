"""The elastoplastic materials (drucker_prager, snow, von_mises) against float64 numpy transcriptions
of their papers' algorithms, computed apart from the library with numpy's SVD:

- the return mapping of a batch of random F per material and dimension (Klár et al. 2016's three
  cases with Tampubolon et al. 2017's volume correction; Stomakhin et al. 2013's clamp and J_P;
  the J2 radial return), to 1e-12, with points inside the yield surface, at the apex (tension),
  sheared, and with repeated singular values;
- the Kirchhoff stress against closed forms that use no SVD (Hencky: tau = 2 mu eps + lambda tr(eps) I
  with eps = log(F F^T) / 2 from an eigendecomposition; snow: the hardened fixed corotated P F^T);
- forward derivatives of the return mapping and the stress by F, E, the material's own constant
  (friction angle, hardening, yield stress) and the internal state against central differences of
  those transcriptions, repeated singular values and the apex included, and reverse mode against
  forward mode;
- the config path: model / material refusals, and a tiny run per material that changes the
  internal state, writes it and resumes bit for bit (drucker_prager in the default suite; snow and
  von_mises are `slow`);
- a 2D Drucker-Prager mound with sides below the friction angle (in its 2D Mohr-Coulomb form) comes
  to rest and stays (no creep), while the same mound with a friction angle below its slope slumps.

Each dimension compiles one program for all three materials (a batch of samples per material, vmap).
"""

from __future__ import annotations

import sys
import tomllib

import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxapic.app.build import build
from jaxapic.app.config import load_config, parse_config, to_toml
from jaxapic.app.driver import execute_run
from jaxapic.app.grad import gradient, traced_keys
from jaxapic.app.options import ConfigError
from jaxapic.app.runfiles import RunWriter, read_group, read_run, restore_state, state_arrays
from jaxapic.diagnostics import total_energy
from jaxapic.grid import Grid
from jaxapic.kernels import QUADRATIC
from jaxapic.loop import frame_arrays
from jaxapic.materials import (
    DruckerPrager,
    DruckerPragerParams,
    Snow,
    SnowParams,
    VonMises,
    VonMisesParams,
)
from jaxapic.model import Model
from jaxapic.particles import make_particles, sample_box
from jaxapic.physics.boundary import Boundary
from jaxapic.schemes import APIC, SCHEMES
from jaxapic.state import Params

# one pytest-xdist worker (make test's --dist loadgroup) runs this file's tests: they share cached
# programs and fixtures, which another worker would compile again
pytestmark = pytest.mark.xdist_group("plasticity")

# --- numpy transcriptions ------------------------------------------------------------------------


def lame(E, nu):
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def svd(F):
    """numpy's SVD with det U = det V = +1 (only det F > 0 here: all sigma > 0)."""
    U, s, Vt = np.linalg.svd(F)
    if np.linalg.det(U) < 0:
        U[:, -1] *= -1
        Vt[-1] *= -1
    return U, s, Vt


def drucker_prager_reference(F, v, E, nu, phi, c):
    """Klár et al. 2016's projection (Case I: dgamma <= 0, unchanged; Case II: |eps_hat| = 0 or
    tr eps > 0, the apex; Case III: back to the cone) on eps = log sigma + v/d - c (Tampubolon et al.
    2017's volume correction v, the apex at eps = c). Returns (F_new, v_new, case)."""
    mu, lam = lame(E, nu)
    U, s, Vt = svd(F)
    d = len(s)
    eps = np.log(s) + v / d - c
    dev = eps - eps.sum() / d
    norm = np.linalg.norm(dev)
    alpha = np.sqrt(2 / 3) * 2 * np.sin(np.radians(phi)) / (3 - np.sin(np.radians(phi)))
    dgamma = norm + (d * lam + 2 * mu) / (2 * mu) * eps.sum() * alpha
    if dgamma <= 0:
        H, case = eps, 1
    elif norm == 0 or eps.sum() > 0:
        H, case = np.zeros(d), 2
    else:
        H, case = eps - dgamma * dev / norm, 3
    H = H + c
    return U @ np.diag(np.exp(H)) @ Vt, v + np.log(s).sum() - H.sum(), case


def snow_reference(F, JP, theta_c, theta_s):
    """Stomakhin et al. 2013: sigma clamped to [1 - theta_c, 1 + theta_s]; F_P = F_E^-1 F F_P^old, so
    J_P <- J_P det F / det F_E. Returns (F_E, J_P, clamped?)."""
    U, s, Vt = svd(F)
    clamped = np.clip(s, 1 - theta_c, 1 + theta_s)
    FE = U @ np.diag(clamped) @ Vt
    return FE, JP * np.linalg.det(F) / np.linalg.det(FE), bool(np.any(clamped != s))


def von_mises_reference(F, ep, E, nu, sigma_y):
    """J2 radial return of the deviatoric Hencky strain to |dev tau| = 2 mu |eps_hat| = sqrt(2/3)
    sigma_y; ep += sqrt(2/3) dgamma. Returns (F_new, ep_new, yielded?)."""
    mu, _ = lame(E, nu)
    U, s, Vt = svd(F)
    eps = np.log(s)
    dev = eps - eps.mean()
    norm = np.linalg.norm(dev)
    dgamma = norm - np.sqrt(2 / 3) * sigma_y / (2 * mu)
    if dgamma > 0:
        eps = eps - dgamma * dev / norm
        ep = ep + np.sqrt(2 / 3) * dgamma
    return U @ np.diag(np.exp(eps)) @ Vt, ep, dgamma > 0


def hencky_stress_reference(F, E, nu):
    """tau = 2 mu eps + lambda tr(eps) I with eps = log(F F^T) / 2 by numpy's eigh (no SVD)."""
    mu, lam = lame(E, nu)
    w, Q = np.linalg.eigh(F @ F.T)
    eps = Q @ np.diag(0.5 * np.log(w)) @ Q.T
    return 2 * mu * eps + lam * np.trace(eps) * np.eye(len(F))


def snow_stress_reference(F, JP, E, nu, xi):
    """P F^T of psi = mu |F - R|^2 + lambda/2 (J - 1)^2 with mu, lambda scaled by exp(xi (1 - J_P)):
    P = 2 mu (F - R) + lambda (J - 1) J F^-T, R = U V^T."""
    mu, lam = np.array(lame(E, nu)) * np.exp(xi * (1 - JP))
    U, _, Vt = svd(F)
    J = np.linalg.det(F)
    P = 2 * mu * (F - U @ Vt) + lam * (J - 1) * J * np.linalg.inv(F).T
    return P @ F.T


def hencky_energy_reference(F, E, nu):
    mu, lam = lame(E, nu)
    eps = np.log(np.linalg.svd(F)[1])
    return mu * np.sum(eps**2) + 0.5 * lam * eps.sum() ** 2


def snow_energy_reference(F, JP, E, nu, xi):
    mu, lam = np.array(lame(E, nu)) * np.exp(xi * (1 - JP))
    U, _, Vt = svd(F)
    return mu * np.sum((F - U @ Vt) ** 2) + 0.5 * lam * (np.linalg.det(F) - 1) ** 2


# --- samples -------------------------------------------------------------------------------------


def random_rotation(rng, d):
    Q, R = np.linalg.qr(rng.normal(size=(d, d)))
    Q = Q * np.sign(np.diag(R))
    Q[:, 0] *= np.linalg.det(Q)
    return Q


def deviatoric_directions(d):
    """Unit deviatoric directions: generic, and (3D) with a repeated pair of principal strains."""
    if d == 2:
        return [np.array([1.0, -1.0]) / np.sqrt(2)]
    generic = np.array([1.0, 0.2, -1.2])
    return [generic / np.linalg.norm(generic), np.array([1.0, 1.0, -2.0]) / np.sqrt(6),
            np.array([-1.0, -1.0, 2.0]) / np.sqrt(6)]


def rotated(rng, eps):
    """F = Q1 diag(exp(eps)) Q2 with random proper rotations."""
    d = len(eps)
    return random_rotation(rng, d) @ np.diag(np.exp(eps)) @ random_rotation(rng, d)


def drucker_prager_samples(d, rng):
    """(F, v, E, nu, phi, c) per sample, each well inside one of the three cases (so central
    differences see one case): compression inside the cone (r = half the cone's radius at that
    pressure), sheared out of it (twice), tension (the apex), and repeated singular values (pure
    compression / tension, and 3D shear with a repeated pair); with v > 0 and c > 0 in some."""
    out = []
    for k in range(30):
        E, nu = 10 ** rng.uniform(3, 5), rng.uniform(0.2, 0.4)
        phi, c, v = rng.uniform(20, 40), [0.0, 0.01][k % 2], [0.0, 0.0, 0.03][k % 3]
        mu, lam = lame(E, nu)
        alpha = np.sqrt(2 / 3) * 2 * np.sin(np.radians(phi)) / (3 - np.sin(np.radians(phi)))
        kind = k % 5
        trace = -rng.uniform(0.02, 0.08) if kind < 3 else rng.uniform(0.02, 0.08)  # of eps' (shifted)
        radius = -(d * lam + 2 * mu) / (2 * mu) * trace * alpha  # the cone's at that pressure
        dev = deviatoric_directions(d)[k % len(deviatoric_directions(d))]
        scale = {0: 0.5, 1: 2.0, 2: 0.0, 3: 0.5, 4: 0.0}[kind] * abs(radius)
        eps_shifted = trace / d + scale * dev
        eps = eps_shifted - v / d + c  # log sigma = eps' - v/d + c
        out.append((rotated(rng, eps), v, E, nu, phi, c))
    # F = I: on the apex (c = 0; values and finite derivatives only), and inside (c > 0)
    return out + [(np.eye(d), 0.0, 1e4, 0.3, 30.0, 0.0), (np.eye(d), 0.0, 1e4, 0.3, 30.0, 0.01)]


def snow_samples(d, rng):
    """(F, J_P, E, nu, theta_c, theta_s, xi): singular values inside the band, beyond either end,
    and repeated (3D: 1.02, 1.02, 0.96)."""
    out = []
    for k in range(24):
        theta_c, theta_s = rng.uniform(0.02, 0.03), rng.uniform(0.005, 0.01)
        sig = {0: rng.uniform(1 - 0.8 * theta_c, 1 + 0.8 * theta_s, d),
               1: rng.uniform(0.9, 1.1, d),
               2: np.array([1.02, 1.02, 0.96][:d]),
               3: np.array([0.99, 0.99, 1.004][:d])}[k % 4]
        if k % 4 == 1:  # not within 1e-3 of a clamp bound (one case for the central differences)
            sig = np.where(np.abs(sig - (1 - theta_c)) < 2e-3, sig - 4e-3, sig)
            sig = np.where(np.abs(sig - (1 + theta_s)) < 2e-3, sig + 4e-3, sig)
        F = rotated(rng, np.log(sig))
        out.append((F, rng.uniform(0.8, 1.2), 10 ** rng.uniform(3, 5), rng.uniform(0.2, 0.4), theta_c,
                    theta_s, rng.uniform(5, 15)))
    return out + [(np.eye(d), 1.0, 1e4, 0.3, 0.025, 0.0075, 10.0)]


def von_mises_samples(d, rng):
    """(F, eps_p, E, nu, sigma_y): deviatoric Hencky strain at 0.5 and 2 times the yield radius, with
    compression or tension, repeated singular values in 3D and a pure volume change."""
    out = []
    for k in range(24):
        E, nu = 10 ** rng.uniform(3, 5), rng.uniform(0.2, 0.4)
        mu, _ = lame(E, nu)
        sigma_y = E * rng.uniform(0.002, 0.02)
        radius = np.sqrt(2 / 3) * sigma_y / (2 * mu)
        dev = deviatoric_directions(d)[k % len(deviatoric_directions(d))]
        factor = [0.5, 2.0, 3.0, 0.0][k % 4]
        eps = rng.uniform(-0.05, 0.05) / d + factor * radius * dev
        out.append((rotated(rng, eps), rng.uniform(0.0, 0.1), E, nu, sigma_y))
    return out + [(np.eye(d), 0.0, 1e4, 0.3, 100.0)]


# --- the library, one program per dimension ------------------------------------------------------

MATERIALS = {"drucker_prager": DruckerPrager(), "snow": Snow(), "von_mises": VonMises()}
SAMPLES = {"drucker_prager": drucker_prager_samples, "snow": snow_samples, "von_mises": von_mises_samples}
STATE = {"drucker_prager": "volume_correction", "snow": "plastic_J", "von_mises": "plastic_strain"}
OWN = {"drucker_prager": "friction_angle", "snow": "hardening", "von_mises": "yield_stress"}
# the outputs differentiated: the return mapping's, and the Hencky stress once (von_mises has the same
# function; snow's is the fixed corotated one of test_materials.py, scaled: its values are checked)
DIFFERENTIATED = {"drucker_prager": ("F", "state", "tau"), "snow": ("F", "state"),
                  "von_mises": ("F", "state")}


def differentiated(name, d):
    """The outputs whose derivatives are checked in dimension d: drucker_prager's in 2D by default
    (the apex, the friction angle, the Hencky stress von_mises shares), every material's in 2D and
    3D with `EVERYTHING` (the `slow` test), to keep the compile time down."""
    return DIFFERENTIATED[name] if EVERYTHING or (d == 2 and name == "drucker_prager") else ()


def stress_checked(name, d):
    """Whether the stress and the energy are checked in dimension d: in 3D by default only
    drucker_prager's (von_mises has the same functions, snow's are test_materials.py's fixed
    corotated ones, scaled by the hardening that 2D checks)."""
    return d == 2 or name == "drucker_prager" or EVERYTHING


EVERYTHING = False  # True: every check in both dimensions (test_every_derivative_... sets it)
# the sample entries of E, of the material's own constant and of the internal state
ENTRY = {"drucker_prager": {"E": 2, "own": 4, "state": 1}, "snow": {"E": 2, "own": 6, "state": 1},
         "von_mises": {"E": 2, "own": 4, "state": 1}}
DIRECTIONS = ("F", "E", "own", "state")


def library_inputs(name, samples):
    """(F (n, d, d), internal {name: (n,)}, params with (n,) leaves) of a material's samples."""
    cols = [jnp.asarray(np.array(c), jnp.float64) for c in zip(*samples, strict=True)]
    F, state, E, nu, *own = cols
    base = dict(youngs_modulus=E, poisson_ratio=nu, bulk_modulus=jnp.zeros_like(E))
    if name == "drucker_prager":
        params = DruckerPragerParams(**base, friction_angle=own[0], cohesion=own[1])
    elif name == "snow":
        params = SnowParams(**base, critical_compression=own[0], critical_stretch=own[1], hardening=own[2])
    else:
        params = VonMisesParams(**base, yield_stress=own[0])
    return F, {STATE[name]: state}, params


def evaluate(name, F, internal, params, cotangents):
    """For a batch of samples: (F after the return mapping, the internal state after, the stress of F,
    the energy density of F), and per differentiated output k the gradient (reverse mode) of
    <cotangents[k], output k> by (F, internal, params): one linearization, transposed per k (None
    where nothing is differentiated)."""
    material = MATERIALS[name]
    count = len(differentiated(name, F.shape[-1]))

    def outputs(F, internal, params):
        F_new, internal_new = material.return_mapping(F, internal, params)
        stress = (material.kirchhoff_stress(F, 1.0, params, internal),) if count == 3 else ()
        return F_new, internal_new[STATE[name]], *stress

    def one(F, internal, params, cotangents):
        grads = None
        if count:
            values, vjp = jax.vjp(outputs, F, internal, params)
            grads = jax.vmap(vjp)(cotangents)
        else:
            values = outputs(F, internal, params)
        if not stress_checked(name, F.shape[-1]):
            return values, grads
        if count < 3:
            values = (*values, material.kirchhoff_stress(F, 1.0, params, internal))
        return (*values, material.energy_density(F, 1.0, params, internal)), grads

    return jax.vmap(one)(F, internal, params, cotangents)


def evaluate_all(inputs: dict) -> dict:
    """`evaluate` of every material in one program, compiled without LLVM's optimisations (it runs
    once, on a few dozen samples: compile time is all its cost)."""
    def run(inputs):
        return {name: evaluate(name, *args) for name, args in inputs.items()}

    return jax.jit(run).lower(inputs).compile(compiler_options={"xla_backend_optimization_level": 0})(inputs)


def references(name, sample):
    """(F_new, internal_new, tau, psi) of one sample by the numpy transcriptions."""
    if name == "drucker_prager":
        F, v, E, nu, phi, c = sample
        F_new, v_new, _ = drucker_prager_reference(F, v, E, nu, phi, c)
        return F_new, v_new, hencky_stress_reference(F, E, nu), hencky_energy_reference(F, E, nu)
    if name == "snow":
        F, JP, E, nu, tc, ts, xi = sample
        F_new, JP_new, _ = snow_reference(F, JP, tc, ts)
        return F_new, JP_new, snow_stress_reference(F, JP, E, nu, xi), snow_energy_reference(F, JP, E, nu, xi)
    F, ep, E, nu, sy = sample
    F_new, ep_new, _ = von_mises_reference(F, ep, E, nu, sy)
    return F_new, ep_new, hencky_stress_reference(F, E, nu), hencky_energy_reference(F, E, nu)


def smooth(name, sample):
    """False at the apex itself (drucker_prager's F = I with c = v = 0), where the projection has no
    derivative: only its finiteness is checked there."""
    return not (name == "drucker_prager" and np.allclose(sample[0], np.eye(len(sample[0])))
                and sample[1] == 0 and sample[5] == 0)


def cotangents_of(name, samples, rng):
    """Cotangents (F, internal, tau) with a leading axis per differentiated output k, random on output
    k and 0 on the others (the stress's scaled by 1/E so that its entries weigh like F's), and the
    random weights."""
    n, d = len(samples), samples[0][0].shape[0]
    E = np.array([s[ENTRY[name]["E"]] for s in samples])
    weights = [rng.normal(size=(n, d, d)), rng.normal(size=n), rng.normal(size=(n, d, d)) / E[:, None, None]]
    count = max(1, len(differentiated(name, d)))  # unused where 0, but a batch axis for vmap
    stacked = [jnp.asarray(np.stack([w if k == j else np.zeros_like(w) for k in range(count)], axis=1))
               for j, w in enumerate(weights[:count])]
    return tuple(stacked), weights


def perturbed(name, sample, direction, dF, h):
    """The sample moved by h along `direction`: F + h dF, the internal state + h, or a constant
    (E or the material's own) times 1 + h."""
    s = list(sample)
    if direction == "F":
        s[0] = sample[0] + h * dF
    else:
        i = ENTRY[name][direction]
        s[i] = sample[i] + h * (1.0 if direction == "state" else sample[i])
    return tuple(s)


def directional(name, grads, samples, direction, dF):
    """<gradient, the tangent of `perturbed`> per sample, from the library's gradients."""
    gF, g_internal, g_params = grads
    if direction == "F":
        return np.einsum("nij,nij->n", gF, dF)
    if direction == "state":
        return g_internal[STATE[name]]
    field = "youngs_modulus" if direction == "E" else OWN[name]
    return getattr(g_params, field) * np.array([s[ENTRY[name][direction]] for s in samples])


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def results(request):
    return compute_results(request.param)


def compute_results(d):
    """(d, per material: the samples, the library's values and per-output gradients, the weights of
    the gradients' functionals): one compiled program per dimension."""
    rng = np.random.default_rng(100 + d)
    samples = {name: make(d, rng) for name, make in SAMPLES.items()}
    inputs, weights = {}, {}
    for name in samples:
        cotangents, weights[name] = cotangents_of(name, samples[name], rng)
        F, internal, params = library_inputs(name, samples[name])
        inputs[name] = (F, internal, params, cotangents)
    got = jax.device_get(evaluate_all(inputs))
    return d, {name: {"samples": samples[name], "values": got[name][0], "grads": got[name][1],
                      "weights": weights[name], "dF": rng.normal(size=(len(samples[name]), d, d))}
               for name in samples}


@pytest.mark.parametrize("name", MATERIALS)
def test_return_mapping_stress_and_energy_match_the_transcriptions(results, name):
    """F after the return mapping and the new internal state to 1e-12, the stress and the energy to
    1e-12 relative, for every sample; every case of the return mapping is among them."""
    d, out = results
    samples = out[name]["samples"]
    F_new, state, *stress = out[name]["values"]
    for i, sample in enumerate(samples):
        want_F, want_state, want_tau, want_psi = references(name, sample)
        where = f"{name} sample {i} (d = {d})"
        np.testing.assert_allclose(F_new[i], want_F, rtol=0, atol=1e-12, err_msg=where)
        np.testing.assert_allclose(state[i], want_state, rtol=0, atol=1e-12, err_msg=where)
        if stress:
            tau, psi = stress
            np.testing.assert_allclose(tau[i], want_tau, rtol=0, err_msg=where,
                                       atol=1e-12 * max(np.abs(want_tau).max(), 1.0))
            np.testing.assert_allclose(psi[i], want_psi, rtol=1e-12, atol=1e-14, err_msg=where)
    assert bool(stress) == stress_checked(name, d)
    if name == "drucker_prager":
        cases = [drucker_prager_reference(*s)[2] for s in samples]
        assert set(cases) == {1, 2, 3}, cases
        assert any(s[1] > 0 and c != 3 for s, c in zip(samples, cases, strict=True))  # v > 0 taken back
    elif name == "snow":
        assert {snow_reference(s[0], s[1], s[4], s[5])[2] for s in samples} == {True, False}
    else:
        assert {von_mises_reference(*s)[2] for s in samples} == {True, False}


@pytest.mark.parametrize("name", MATERIALS)
def test_inside_the_yield_surface_F_is_unchanged(results, name):
    """Samples in the elastic region come back as they went in (to round-off), their state too."""
    d, out = results
    samples = out[name]["samples"]
    F_new, state, *_ = out[name]["values"]
    inside = [i for i, s in enumerate(samples) if
              (name == "drucker_prager" and drucker_prager_reference(*s)[2] == 1 and s[1] == 0)
              or (name == "snow" and not snow_reference(s[0], s[1], s[4], s[5])[2])
              or (name == "von_mises" and not von_mises_reference(*s)[2])]
    assert len(inside) >= 3
    for i in inside:
        np.testing.assert_allclose(F_new[i], samples[i][0], rtol=0, atol=1e-13)
        np.testing.assert_allclose(state[i], samples[i][1], rtol=0, atol=1e-13)


@pytest.mark.parametrize("results", [2], indirect=True, ids=["2d"])
@pytest.mark.parametrize("direction", DIRECTIONS)
def test_derivatives_match_central_differences(results, direction):
    """Reverse mode (what simulation gradients use; its linearization is the custom JVP) of
    <w_k, output_k> for each output of drucker_prager (F after the return mapping, the volume
    correction after, the Hencky stress) by F, E, the friction angle and the volume correction,
    against central differences of the numpy transcriptions (h = 1e-6, relative for the
    constants): repeated singular values and the apex's region included; finite everywhere, F = I
    included. (Snow's, von_mises's and 3D's: test_every_derivative_matches_central_differences.)"""
    d, out = results
    check_derivatives(out, d, "drucker_prager", direction)


def check_derivatives(out, d, name, direction):
    r = out[name]
    samples, dF = r["samples"], r["dF"]
    h = 1e-6
    for k, what in enumerate(differentiated(name, d)):
        got = directional(name, jax.tree.map(lambda a, k=k: a[:, k], r["grads"]), samples, direction, dF)
        assert np.all(np.isfinite(got)), (name, what, direction)
        keep = [i for i, s in enumerate(samples) if smooth(name, s)]
        fd = np.empty(len(keep))
        for j, i in enumerate(keep):
            plus = references(name, perturbed(name, samples[i], direction, dF[i], h))[k]
            minus = references(name, perturbed(name, samples[i], direction, dF[i], -h))[k]
            fd[j] = np.sum(r["weights"][k][i] * (np.asarray(plus) - np.asarray(minus))) / (2 * h)
        np.testing.assert_allclose(got[keep], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max() + 1e-9,
                                   err_msg=f"{name}: d<w, {what}>/d{direction} (d = {d})")


@pytest.mark.slow
@pytest.mark.parametrize("d", [2, 3])
def test_every_derivative_matches_central_differences(monkeypatch, d):
    """The checks of `test_derivatives_match_central_differences` and of the values for every
    material (snow's and von_mises's derivatives, and 3D's, beyond the default suite's)."""
    monkeypatch.setattr(sys.modules[__name__], "EVERYTHING", True)
    d, out = compute_results(d)
    for name in MATERIALS:
        test_return_mapping_stress_and_energy_match_the_transcriptions((d, out), name)
        for direction in DIRECTIONS:
            check_derivatives(out, d, name, direction)


# --- the config path -----------------------------------------------------------------------------


@pytest.mark.parametrize("overrides, message", [
    (["physics.model=elastoplastic"], 'physics.model = "elastoplastic" needs physics.material (its default '
     '"fixed_corotated" is not one of this model\'s); allowed: "drucker_prager", "snow", "von_mises"'),
    (["physics.model=elastoplastic", "physics.material=neo_hookean"], 'physics.material = "neo_hookean" with '
     'physics.model = "elastoplastic": a material of physics.model = "elastic"; allowed: "drucker_prager"'),
    (["physics.model=elastic", "physics.material=snow"], 'physics.material = "snow" with physics.model = '
     '"elastic": a material of physics.model = "elastoplastic"; allowed: "fixed_corotated", "neo_hookean"'),
    (["physics.model=elastoplastic", "physics.material=snow", "physics.friction_angle=20"],
     "physics.friction_angle = 20: a parameter of physics.material = 'drucker_prager', not of "
     'physics.material = "snow"'),
    (["physics.model=fluid_wc", "physics.yield_stress=5"],
     "physics.yield_stress = 5: a parameter of physics.material = 'von_mises', not of physics.model = "
     '"fluid_wc"'),
    (["physics.model=elastoplastic", "physics.material=drucker_prager", "physics.friction_angle=90"],
     "physics.friction_angle = 90: expected a number in (0, 90), open"),
])
def test_config_refuses_a_material_of_another_model_and_keys_of_another_material(overrides, message):
    with pytest.raises(ConfigError) as err:
        load_config(None, overrides)
    assert message in str(err.value)


def test_config_writes_the_keys_of_its_own_material_only():
    """A run's written config (resume reads it back) holds its material's own keys and no other's."""
    sand = load_config(None, ["physics.model=elastoplastic", "physics.material=drucker_prager",
                              "physics.friction_angle=35"])
    text = to_toml(sand)
    assert "friction_angle = 35.0" in text and "cohesion = 0.0" in text and "hardening" not in text
    assert parse_config(tomllib.loads(text)) == sand
    elastic = load_config(None, ["physics.model=elastic"])
    assert "friction_angle" not in to_toml(elastic)
    assert parse_config(tomllib.loads(to_toml(elastic))) == elastic


# the frictional floor these tests were measured on (the config's floor is sticky): walls that separate,
# with Coulomb friction 0.5, so that the wall friction is in the programs they check
FRICTION_FLOOR = ['boundary.kind="separate"', "boundary.friction=0.5"]
COLUMN = ["grid.shape=[20,16]", "scene.width=0.03", "scene.height=0.03", "devices=1", "time.dt=1e-4",
          *FRICTION_FLOOR]


def test_a_column_through_the_config_changes_writes_and_restores_its_internal_state(tmp_path):
    """configs/granular_column.toml, shrunk: the scene stands on the floor against the left wall,
    the material's own parameters reach the params and ``jaxapic grad``'s keys, 6 steps (one jitted
    step) change the volume correction where the sand is in tension, J stays det of the projected
    F, and the state goes through a run file's checkpoint and back bit for bit (what ``--resume``
    reads), internal state included."""
    exp = build(load_config("configs/granular_column.toml", COLUMN + ["physics.friction_angle=35"]))
    assert isinstance(exp.model.material, DruckerPrager) and exp.model.walls.friction == 0.5
    assert float(exp.params.material.friction_angle) == 35.0  # its own parameters: set, and grad keys
    assert {"physics.friction_angle", "physics.cohesion", "physics.youngs_modulus"} <= set(traced_keys(exp))
    x, dx = np.asarray(exp.particles.x), exp.grid.dx
    for axis in (0, 1):  # the column fills [3 dx, 3 dx + 0.03] (a sub-cell inside it)
        assert 3 * dx < x[:, axis].min() < 3.5 * dx
        assert 3 * dx + 0.03 - dx / 2 < x[:, axis].max() < 3 * dx + 0.03
    init = jax.jit(exp.model.init)  # one program, not the many small ones of eager P2G
    state = init(exp.particles)
    np.testing.assert_array_equal(state.particles.internal["volume_correction"], 0.0)
    step = jax.jit(exp.model.step)
    for _ in range(6):
        state = step(state, exp.params, exp.dt)
    p = state.particles
    assert np.sum(np.asarray(p.internal["volume_correction"]) > 0) >= 10
    np.testing.assert_allclose(p.J, np.linalg.det(p.F), rtol=1e-13)
    path = tmp_path / "run.h5"
    writer = RunWriter.create(path, to_toml(exp.resolved_config), "test")
    writer.append({"step": np.array([6]), "time": np.array([6 * exp.dt])},
                  {"step": np.array([6]), "time": np.array([6 * exp.dt]),
                   **{k: v[None] for k, v in frame_arrays(state).items()}})
    writer.checkpoint(state_arrays(state))
    writer.close()
    writer, arrays = RunWriter.reopen(path)
    writer.close()
    assert "particles/internal/volume_correction" in arrays
    restored = restore_state(init(exp.particles), arrays)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(a, b)


def test_wall_friction_matches_coulomb_and_is_off_at_zero():
    """Boundary.apply with friction mu_b on slip and separate walls against a numpy transcription
    of Stomakhin et al. 2013, Sec. 8 (where v points into a wall, v_t shrinks by mu_b |v_n| and stops
    past it; then the wall's normal rule); friction 0 traces the frictionless program."""
    grid = Grid((7, 6), 0.1)
    rng = np.random.default_rng(5)
    v = rng.normal(size=(2, 7, 6))
    v[:, 0, 0] = [-1.0, 0.1]  # a corner node
    for kind in ("slip", "separate"):
        wall = Boundary(kind, 2, 0.5)
        low, high = wall.wall_masks(grid)
        want = v.copy()
        for a in range(2):
            pressing = (low[a] & (want[a] < 0)) | (high[a] & (want[a] > 0))
            t = want[1 - a]
            scale = np.maximum(0.0, 1 - 0.5 * np.abs(want[a]) / np.maximum(np.abs(t), 1e-300))
            want[1 - a] = np.where(pressing, scale * t, t)
        for a in range(2):
            into = (low[a] & (want[a] < 0)) | (high[a] & (want[a] > 0))
            want[a] = np.where((low[a] | high[a]) if kind == "slip" else into, 0.0, want[a])
        np.testing.assert_allclose(jax.jit(lambda u, wall=wall: wall.apply(u, grid))(v), want, atol=1e-15)
        jaxpr = lambda wall: str(jax.make_jaxpr(lambda u: wall.apply(u, grid))(v))  # noqa: E731
        assert jaxpr(Boundary(kind, 2, 0.0)) == jaxpr(Boundary(kind, 2))
    with pytest.raises(ValueError, match="friction acts on"):
        Boundary("sticky", 2, 0.5)
    with pytest.raises(ConfigError, match="boundary.friction = 0.5 with boundary.kind"):
        load_config(None, ["boundary.kind=sticky", "boundary.friction=0.5"])


RUN = ["grid.shape=[16,16]", "grid.dx=0.0625", "devices=1", "scene.kind=box", "scene.lo=[0.3,0.14]",
       "scene.hi=[0.55,0.4]", "scene.velocity=[0,-3]", "physics.gravity=[0,-9.8]", "boundary.kind=sticky",
       "boundary.thickness=2", "time.steps=6", "time.save_every=3", "time.dt=0.002", "scene.density=1000",
       "physics.youngs_modulus=1e5", "physics.model=elastoplastic"]
INITIAL = {"drucker_prager": 0.0, "snow": 1.0, "von_mises": 0.0}


@pytest.mark.slow
@pytest.mark.parametrize("name", MATERIALS)
def test_a_run_changes_writes_and_resumes_the_internal_state(tmp_path, monkeypatch, name):
    """A block of 64 particles hits the floor for 6 steps (``jaxapic run``'s driver): the internal
    state changes, J is det of the projected F, the output's /state holds the internal state, and
    a run cut after its step-3 checkpoint resumes to the same file bit for bit."""
    config = tmp_path / "empty.toml"
    config.write_text("")
    overrides = [*RUN, f"physics.material={name}"]
    quiet = lambda *a: None  # noqa: E731
    full = execute_run(config, overrides, out=tmp_path / "full.h5", log=quiet)
    real, calls = RunWriter.checkpoint, []

    def cut(self, arrays):
        real(self, arrays)
        calls.append(int(arrays["step"]))
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(RunWriter, "checkpoint", cut)
    with pytest.raises(KeyboardInterrupt):
        execute_run(config, overrides, out=tmp_path / "cut.h5", log=quiet)
    monkeypatch.undo()
    assert calls == [0, 3]
    execute_run(resume=tmp_path / "cut.h5", log=quiet)
    with h5py.File(full) as f, h5py.File(tmp_path / "cut.h5") as g:
        want, got = read_group(f), read_group(g)
    assert set(got) == set(want)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    state = want[f"state/particles/internal/{STATE[name]}"]
    assert state.shape == (64,) and np.sum(state != INITIAL[name]) >= 5, state
    F, J = want["state/particles/F"], want["state/particles/J"]
    np.testing.assert_allclose(J, np.linalg.det(F), rtol=1e-13)
    assert np.any(np.abs(F - np.eye(2)) > 1e-3)


# --- a sand pile at rest ---------------------------------------------------------------------------

PILE_DX, PILE_WALL, PILE_SLOPE, PILE_PHI = 0.01, 3, 15.0, 30.0


def sand_pile_motion(friction_angles: tuple[float, ...], steps: int = 1500, window: int = 300):
    """A 2D Drucker-Prager mound (E = 1e5, nu = 0.3, 2200 kg/m^3, APIC, quadratic) on a floor with
    Coulomb friction 0.5, released stress-free under gravity: a layer 1 cm deep from wall to wall
    with a trapezoid 3 cm high on it (top 4 cm wide, sides at `PILE_SLOPE` degrees; grid 48 x 16 of
    1 cm, 472 particles). Returns (max particle speed over the last `window` steps, max particle
    displacement over them in dx, max displacement from the start in dx, the crest's drop in dx,
    sqrt(g H) with H the height over the floor)."""
    dx, b = PILE_DX, PILE_WALL
    grid = Grid((48, 16), dx)
    floor, base, height, top = b * dx, 0.01, 0.03, 0.04
    run = height / np.tan(np.deg2rad(PILE_SLOPE))
    x, vol = sample_box([floor, floor], [grid.shape[0] * dx - floor, floor + base + height], dx, 2)
    x = np.asarray(x)
    slope = np.tan(np.deg2rad(PILE_SLOPE))
    surface = base + np.clip((top / 2 + run - np.abs(x[:, 0] - 0.24)) * slope, 0, height)
    x = x[x[:, 1] - floor < surface]
    model = Model(APIC(QUADRATIC), grid, material=DruckerPrager(), walls=Boundary("separate", b, 0.5))
    E, nu, rho = 1e5, 0.3, 2200.0
    mu, lam = lame(E, nu)
    dt = 0.4 * dx / np.sqrt((lam + 2 * mu) / rho)  # CFL 0.4 of the P-wave speed: 5.1e-4 s
    start_state = model.init(model.prepare(make_particles(jnp.asarray(x), mass=rho * vol, volume=vol)))

    @jax.jit
    @jax.vmap
    def settle(friction_angle):
        params = Params(gravity=jnp.array([0.0, -9.8]), material=DruckerPragerParams(
            youngs_modulus=E, poisson_ratio=nu, friction_angle=friction_angle))
        state = start_state
        state = jax.lax.fori_loop(0, steps - window, lambda _, s: model.step(s, params, dt), state)
        start = state.particles.x

        def body(s, _):
            s = model.step(s, params, dt)
            return s, jnp.max(jnp.linalg.norm(s.particles.v, axis=1))

        state, speed = jax.lax.scan(body, state, None, length=window)
        end = state.particles.x
        return (jnp.max(speed), jnp.max(jnp.abs(end - start)) / dx, jnp.max(jnp.abs(end - x)) / dx,
                (x[:, 1].max() - jnp.max(end[:, 1])) / dx)

    speed, creep, moved, sunk = (np.asarray(a) for a in settle(jnp.asarray(friction_angles)))
    return speed, creep, moved, sunk, float(np.sqrt(9.8 * (base + height)))


def test_a_sand_pile_below_the_friction_angle_comes_to_rest_and_stays():
    """The mound of `sand_pile_motion`, sides at 15 degrees, phi = 30, over 0.77 s (1500 steps).
    In 2D, Klar et al.'s cone |eps_hat| + (2 lambda + 2 mu) / (2 mu) tr(eps) alpha <= 0 is, in the
    principal Kirchhoff stresses, |tau_1 - tau_2| <= -sqrt(2) alpha (tau_1 + tau_2): Mohr-Coulomb with
    sin(phi_2D) = sqrt(2) alpha(phi), phi_2D = 27.5 degrees at phi = 30, so an infinite cohesionless
    slope of 15 degrees is stable (it is for phi >= 17.6). Bounds: no particle ends more than 1 dx
    from where it started (the pile settles about 0.5 dx into the floor's wall layer, the elastic sag
    is 0.013 dx); over the last 300 steps (0.15 s) none moves faster than 1% of sqrt(g H) = 0.63 m/s,
    the speed scale of a slope that fails, and none more than 0.05 dx (no creep). Measured: 0.52 dx,
    1.5e-3 m/s, 0.021 dx. The control, the same mound with phi = 10 (phi_2D = 8.2 < 15) in the same
    vmapped call, slumps (4.5 dx measured; bound 2 dx), so a return mapping that never yields fails."""
    (speed, _), (creep, _), (moved, slumped), _, scale = sand_pile_motion((PILE_PHI, 10.0))
    assert moved < 1.0, moved
    assert speed < 0.01 * scale, (speed, scale)
    assert creep < 0.05, creep
    assert slumped > 2.0, slumped  # the control: the same mound with phi = 10 degrees does slump


def incline_slide(angles: tuple[float, ...], steps: int = 600):
    """A cohesive Drucker-Prager block (8 x 3 cm, phi = 30, cohesion 0.01: it keeps its vertical
    faces) resting on the floor of a 48 x 12 grid of 1 cm, walls "separate" with Coulomb friction
    mu_b = tan 30, under gravity tilted by each of `angles` (degrees): the incline. Returns the times
    (steps,) and the block's mean x displacement at each step, (len(angles), steps), and mu_b."""
    dx, b = 0.01, 3
    grid, floor, mu_b = Grid((48, 12), dx), b * dx, float(np.tan(np.deg2rad(30.0)))
    x, vol = sample_box([floor + 0.04, floor], [floor + 0.12, floor + 0.03], dx, 2)
    E, nu, rho = 1e5, 0.3, 2200.0
    mu, lam = lame(E, nu)
    dt = 0.4 * dx / np.sqrt((lam + 2 * mu) / rho)
    model = Model(APIC(QUADRATIC), grid, material=DruckerPrager(), walls=Boundary("separate", b, mu_b))
    start = model.init(model.prepare(make_particles(x, mass=rho * vol, volume=vol)))

    @jax.jit
    @jax.vmap
    def slide(angle):
        t = jnp.deg2rad(angle)
        params = Params(gravity=9.8 * jnp.stack([jnp.sin(t), -jnp.cos(t)]), material=DruckerPragerParams(
            youngs_modulus=E, poisson_ratio=nu, friction_angle=30.0, cohesion=0.01))

        def body(s, _):
            s = model.step(s, params, dt)
            return s, jnp.mean(s.particles.x[:, 0])

        return jax.lax.scan(body, start, None, length=steps)[1] - jnp.mean(x[:, 0])

    return dt * np.arange(1, steps + 1), np.asarray(slide(jnp.asarray(angles))), mu_b, dx


@pytest.mark.xdist_group("incline")  # its own programs: free to run on either worker
def test_a_block_on_an_incline_slides_by_coulomb_above_the_friction_angle_and_stops_below():
    """The block of `incline_slide` on inclines of 20 and 40 degrees with floor friction tan 30
    (0.31 s, 600 steps). Below the friction angle it stops: over the last 100 steps it moves less
    than 0.01 dx (measured 7e-4 dx, after settling 0.66 dx into place). Above it slides with
    Coulomb's acceleration g (sin theta - mu_b cos theta) = 1.965 m/s^2: the parabola fitted to the
    second half of its path gives 1.963 (0.1%; 0.5% at 35 degrees, 0.2% at 45); bound 3%. Watched
    fail: with the wall friction halved the 20 degree block keeps sliding (1.2 dx per 100 steps),
    with it 1.2x too strong the 40 degree acceleration is 43% short. (A cohesionless block would
    slump at its vertical faces; a cohesionless layer 2 cm deep still creeps at 20 degrees, 0.19 dx
    per 100 steps at the end of the same run: recorded in docs/results.md.)"""
    t, disp, mu_b, dx = incline_slide((20.0, 40.0))
    assert abs(disp[0, -1] - disp[0, -101]) < 0.01 * dx, (disp[0, -1] - disp[0, -101]) / dx
    half = len(t) // 2
    fitted = 2 * np.polyfit(t[half:], disp[1, half:], 2)[0]
    coulomb = 9.8 * (np.sin(np.deg2rad(40.0)) - mu_b * np.cos(np.deg2rad(40.0)))
    assert abs(fitted / coulomb - 1) < 0.03, (fitted, coulomb)


# a tiny granular column (78 particles, L0 = 3.2 cells, 24 x 16 nodes of 1/64 m) thrown at 0.2 m/s
# along the floor: 150 steps (0.063 s) of its collapse, float64
COLLAPSE = ["grid.shape=[24,16]", "grid.dx=0.015625", "time.steps=150", "devices=1", *FRICTION_FLOOR,
            "scene.velocity=[0.2,0.0]"]  # the velocity last: the energy budget's column drops it


@pytest.mark.slow  # make test-all: reverse mode through the return mapping compiles in about 35 s
def test_gradients_through_a_collapse_match_central_differences():
    """d (distance to target positions) / d (E, friction angle, initial velocity) through the
    column's first 150 steps (reverse mode, 4 checkpoints: the memory-bounded loop) against central
    differences: relative error < 1e-4 (measured 3.9e-5 for E, whose derivative is tiny, -9.3e-13;
    1.6e-7 friction angle; 5.2e-8 velocity). The run passes through what makes plasticity's
    derivatives fail: F = I at the start (every singular value repeated), particles on the cone's
    apex (sand in tension at the free surface: their volume correction grows) and sheared onto the
    cone (the derivative by the friction angle, which matters only there, is not 0)."""
    exp = build(load_config("configs/granular_column.toml", COLLAPSE))
    target = np.asarray(exp.particles.x) + np.array([0.02, -0.01])
    result = gradient(exp, "target_positions", ["physics.youngs_modulus", "physics.friction_angle",
                                                "scene.velocity"], target=target, checkpoints=4, check=True)
    for key, err in result.relative_error.items():
        assert err < 1e-4, (key, result.grad[key], result.finite_difference[key])
    assert abs(result.grad["physics.friction_angle"]) > 1e-9, result.grad
    step = exp.model.step_function()
    state = jax.jit(lambda s: jax.lax.fori_loop(0, 150, lambda _, s: step(s, exp.params, exp.dt), s))(
        exp.initial_state())
    apex = np.asarray(state.particles.internal["volume_correction"]) > 0
    assert 0 < apex.sum() < exp.particles.num, apex.sum()


@pytest.mark.xdist_group("collapse_energy")  # its own programs: free to run on either worker
def test_a_collapse_dissipates_the_energy_it_releases_and_never_gains_any(tmp_path):
    """The energy budget of the tiny column (`COLLAPSE` at rest, `jaxapic run` for 1200 steps, 0.5 s):
    the total energy (kinetic + affine + elastic + gravitational, recorded every 5 steps) never
    grows from one record to the next by more than 1e-4 of the potential energy released (measured:
    it falls at every record, by at least 9.7e-6 of it), and the column comes to rest (kinetic
    energy 2.4e-6 of its peak; bound 1e-3) with at least 95% of the released energy dissipated
    (measured 99.8%: friction on the floor, plastic flow, the transfers). Watched fail: without the
    return mapping the column stands as an elastic block, releases 0.33 J instead of 4.7 J and
    dissipates 34% of it."""
    at_rest = COLLAPSE[:-1] + ["time.steps=1200", "time.save_every=1200"]
    path = execute_run("configs/granular_column.toml", at_rest, out=tmp_path / "collapse.h5",
                       log=lambda *_: None)
    d = read_run(path)["diagnostics"]
    E = total_energy(d)
    released = d["potential_energy"][0] - d["potential_energy"].min()
    assert np.max(np.diff(E)) <= 1e-4 * released, np.max(np.diff(E)) / released
    assert d["kinetic_energy"][-1] < 1e-3 * d["kinetic_energy"].max()
    assert E[0] - E[-1] >= 0.95 * released, (E[0] - E[-1]) / released


def pieces(x: np.ndarray, reach: float) -> np.ndarray:
    """The sizes of the connected pieces of a particle cloud (n, d), largest first: particles closer
    than `reach` belong to the same piece."""
    near = np.linalg.norm(x[:, None] - x[None], axis=-1) < reach
    label = np.full(len(x), -1)
    for seed in range(len(x)):
        if label[seed] < 0:
            label[seed], stack = seed, [seed]
            while stack:
                new = np.nonzero(near[stack.pop()] & (label < 0))[0]
                label[new] = seed
                stack.extend(new)
    return np.sort(np.unique(label, return_counts=True)[1])[::-1]


def test_pieces_counts_connected_clouds():
    x = np.array([[0.0, 0], [0.5, 0], [1.0, 0.2], [5, 5], [5.4, 5], [9, 0]])
    assert pieces(x, 0.6).tolist() == [3, 2, 1]


@pytest.mark.xdist_group("snowball")  # its own programs: free to run on either worker
def test_a_snowball_breaks_on_a_wall_where_an_elastic_ball_bounces_off():
    """configs/snowball.toml at half its resolution (540 particles, 800 steps, 0.2 s): the snow ball
    (Stomakhin et al. 2013's constants) hits the right wall at 5 m/s, stays there and breaks: at
    least two pieces of 1% of its particles or more (a gap of one cell parts them; measured 492,
    46) and its plastic J_P changed for most particles (measured 0.70 to 6.8). The control, the
    same ball whose clamp never acts (theta_c = 0.9, theta_s = 10), is one piece and bounces back
    (its centre 0.33 m left of where the snowball's ends)."""
    exp = build(load_config("configs/snowball.toml", ["grid.shape=[65,33]", "grid.dx=0.015625", "devices=1"]))
    step = exp.model.step_function()

    @jax.jit
    @jax.vmap
    def run(theta_c, theta_s):
        params = eqx.tree_at(lambda p: (p.material.critical_compression, p.material.critical_stretch),
                             exp.params, (theta_c, theta_s))
        state = jax.lax.fori_loop(0, 800, lambda _, s: step(s, params, exp.dt), exp.initial_state())
        return state.particles.x, state.particles.internal["plastic_J"]

    x, JP = (np.asarray(a) for a in run(jnp.array([2.5e-2, 0.9]), jnp.array([7.5e-3, 10.0])))
    n = exp.particles.num
    snow, ball = pieces(x[0], exp.grid.dx), pieces(x[1], exp.grid.dx)
    assert np.sum(snow >= 0.01 * n) >= 2, snow[:5]
    assert np.mean(np.abs(JP[0] - 1) > 1e-3) > 0.5
    assert np.max(np.abs(JP[1] - 1)) < 1e-6, np.max(np.abs(JP[1] - 1))
    assert ball.tolist() == [n], ball[:5]
    assert x[1][:, 0].mean() < x[0][:, 0].mean() - 0.2, (x[0][:, 0].mean(), x[1][:, 0].mean())


@pytest.mark.slow  # make test-all: 12 s (the snowball, the incline and the collapse run in make test)
def test_a_von_mises_bar_bends_permanently_under_its_own_weight():
    """configs/plastic_bar.toml at half its resolution (272 particles): the cantilever hangs under
    gravity for 1000 steps (0.34 s), then gravity is switched off for 1000 more. Elastic (yield
    stress 1e9) its tip swings about its elastic sag, 0.067 m on average (Euler-Bernoulli under its
    own weight: 1.5 rho g L^4 / (E w^2) = 0.059 m; bound 30%), and afterwards about the straight bar
    (mean -0.008 m; bound 0.015). With the config's yield stress 4.5e4 Pa, between first yield at the
    root (5.9e4 in the elastic solution) and the plastic collapse (3.9e4), it sags more (0.085) and
    keeps a permanent set once unloaded (mean 0.022 m; bound > 0.015), with plastic strain at the
    root (max 0.21)."""
    exp = build(load_config("configs/plastic_bar.toml", ["grid.shape=[32,20]", "grid.dx=0.03125",
                                                         "devices=1"]))
    step = exp.model.step_function()
    start = exp.initial_state()
    x0 = np.asarray(start.particles.x)
    tip = x0[:, 0] > x0[:, 0].max() - exp.grid.dx

    @jax.jit
    @jax.vmap
    def run(yield_stress):
        params = eqx.tree_at(lambda p: p.material.yield_stress, exp.params, yield_stress)

        def body(s, i):  # gravity for the first 1000 steps, none after: one compiled step
            loaded = eqx.tree_at(lambda p: p.gravity, params, jnp.where(i < 1000, 1.0, 0.0) * params.gravity)
            s = step(s, loaded, exp.dt)
            return s, jnp.mean(s.particles.x[tip, 1])

        state, tip_y = jax.lax.scan(body, start, jnp.arange(2000))
        return tip_y[:1000], tip_y[1000:], jnp.max(state.particles.internal["plastic_strain"])

    hanging, released, plastic = (np.asarray(a) for a in run(jnp.array([1e9, 4.5e4])))
    y0 = x0[tip, 1].mean()
    sag, residual = y0 - hanging.mean(axis=1), y0 - released.mean(axis=1)
    rho, g, L, w, E = 1000.0, 9.8, 0.5, 0.125, 1e6
    assert abs(sag[0] / (1.5 * rho * g * L ** 4 / (E * w ** 2)) - 1) < 0.3, sag
    assert abs(residual[0]) < 0.015 and plastic[0] == 0.0, (residual, plastic)
    assert sag[1] > sag[0] and residual[1] > 0.015 and plastic[1] > 0.05, (sag, residual, plastic)


RUN_3D = ["grid.shape=[12,12,12]", "grid.dx=0.0833333333", "scene.lo=[0.3,0.17,0.3]",
          "scene.hi=[0.55,0.42,0.55]", "scene.velocity=[0,-3,0]"]


@pytest.mark.slow  # make test-all: 60 compiled runs
@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", MATERIALS)
@pytest.mark.parametrize("scheme", list(SCHEMES))
def test_every_scheme_runs_every_material(scheme, name, d):
    """6 steps of the block of `RUN` (2D) or a 3D one hitting a sticky floor, with every transfer
    scheme: finite, and the material's internal state changed where the block hit."""
    overrides = [*RUN, f"physics.material={name}", f"scheme.name={scheme}"]
    if d == 3:
        overrides += [*RUN_3D, "physics.gravity=[0,-9.8,0]"]
    exp = build(load_config(None, overrides))
    run = exp.run()
    assert all(np.all(np.isfinite(v)) for v in run.diagnostics.values())
    state = np.asarray(run.state.particles.internal[STATE[name]])
    assert np.sum(state != INITIAL[name]) >= 5, (scheme, name, d)


@pytest.mark.parametrize("name", MATERIALS)
def test_the_3d_step_calls_no_lapack(name):
    """The 3D elastoplastic step lowers to no LAPACK custom call: its SVD is `jacobi_svd`'s. With
    particles over several host devices, jnp.linalg.svd's LAPACK call in the same loop as the grid's
    psum deadlocks in jaxlib 0.10.2 (from about 4000 particles per device on 2 cores: the 3D
    granular column of configs/ hung at step 0). The library's SVD swapped back for jnp.linalg.svd
    fails here."""
    exp = build(load_config(None, [*RUN, f"physics.material={name}", *RUN_3D, "physics.gravity=[0,-9.8,0]"]))
    state = exp.model.init(exp.particles)
    text = jax.jit(exp.model.step_function()).lower(state, exp.params, exp.dt).as_text()
    assert "lapack" not in text.lower(), name
