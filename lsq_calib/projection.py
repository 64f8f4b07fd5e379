"""Per-Gaussian EWA projection, written once symbolically in casadi, with generated Jacobians.

For one 3D Gaussian (mean ``mu_world`` (3) m, log-scales ``s`` (3) log m, rotation
``r`` (3) axis-angle rad with ``R_gauss = exp(r)`` mapping the Gaussian's principal axes
into the world) seen by a pinhole camera at pose ``exp(xi) @ T_cam_world`` the kernel returns

    q = [u, v, depth, conic_uu, conic_uv, conic_vv]

* ``(u, v)`` pixel of the mean, ``depth`` its camera z (m);
* the conic is the inverse of the EWA image covariance
  ``Sigma_2d = J W Sigma W^T J^T + dilation * I`` (px^2), ``Sigma = R diag(exp(2 s)) R^T``,
  ``W`` the camera rotation and ``J`` the Jacobian of the perspective projection at the mean;

plus the image covariance itself (forward only, used for pixel footprints) and, on request,
``dq / d[mu (3), s (3), r (3), rho (3), phi (3)]`` (6, 15), where ``xi = [rho, phi]`` is the left
perturbation of ``T_cam_world`` (``T <- exp(xi) @ T``), evaluated at ``xi = 0``. The camera is a pinhole (distorted recordings are
undistorted when read, :mod:`lsq_calib.lens`).

The symbolic function is evaluated over all Gaussians at once with ``casadi.Function.map``;
it can be JIT-compiled with the system C compiler (``jit=True``), with the casadi virtual
machine as fallback when compilation fails. Renders evaluate it at ``xi = 0``: a second pair of
functions with ``xi = 0`` substituted before code generation (the derivatives are taken first)
skips the pose exponential, a third of the instructions, with the same values to the last bit.
With ``jit=True`` those are generated as C by casadi with a small row driver, compiled once per
process and called through ctypes on both cores (:class:`_NativeKernel`): the same values again,
without casadi's per-call map machinery or the input and output copies.
"""
from __future__ import annotations

import atexit
import ctypes
import logging
import os
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from .camera import Camera
from .errors import ConfigError

log = logging.getLogger(__name__)

#: Names of the kernel outputs, in order (rows of the Jacobian).
OUTPUT_NAMES = ("u", "v", "depth", "conic_uu", "conic_uv", "conic_vv")
#: Names of the differentiated inputs, in order (columns of the Jacobian).
INPUT_NAMES = ("mean", "log_scale", "rotation", "rho", "phi")
N_OUT = 6
N_DIFF = 15
N_GAUSS_IN = 9  # mean, log_scale, rotation
N_CAM_IN = 23  # R_cam_world (9, row-major), t_cam_world (3), xi (6), fx, fy, cx, cy, dilation


# --------------------------------------------------------------------------- symbolic pieces
def _skew(v: ca.SX) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def _rodrigues_coefficients(phi: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """``sin t / t``, ``(1 - cos t) / t^2``, ``(t - sin t) / t^3`` with Taylor series near 0.

    The exact branch never sees ``t = 0`` (its argument is replaced there), so neither the
    values nor the generated derivatives can become NaN.
    """
    t2 = ca.dot(phi, phi)
    small = t2 < 1e-8
    t2s = ca.if_else(small, 1.0, t2)
    t = ca.sqrt(t2s)
    a = ca.if_else(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, ca.sin(t) / t)
    b = ca.if_else(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - ca.cos(t)) / t2s)
    c = ca.if_else(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (t - ca.sin(t)) / (t2s * t))
    return a, b, c


def _so3_exp(phi: ca.SX) -> ca.SX:
    a, b, _ = _rodrigues_coefficients(phi)
    K = _skew(phi)
    return ca.SX.eye(3) + a * K + b * (K @ K)


def _se3_exp(xi: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Rotation (3, 3) and translation (3,) of ``exp(xi)``, ``xi = [rho, phi]``."""
    rho, phi = xi[0:3], xi[3:6]
    a, b, c = _rodrigues_coefficients(phi)
    K = _skew(phi)
    K2 = K @ K
    R = ca.SX.eye(3) + a * K + b * K2
    V = ca.SX.eye(3) + b * K + c * K2  # left Jacobian of SO(3)
    return R, V @ rho


def _projection_expressions() -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """Symbolic inputs ``(g (9), c (23))`` and outputs ``(q (6), cov2d (3), dq/d[g, xi] (6, 15))``."""
    g = ca.SX.sym("g", N_GAUSS_IN)
    c = ca.SX.sym("c", N_CAM_IN)
    mu, log_s, rot = g[0:3], g[3:6], g[6:9]
    R_cam_world = ca.reshape(c[0:9], 3, 3).T  # row-major in, casadi is column-major
    t_cam_world = c[9:12]
    xi = c[12:18]
    fx, fy, cx, cy, dilation = c[18], c[19], c[20], c[21], c[22]

    R_pert, t_pert = _se3_exp(xi)
    W = R_pert @ R_cam_world  # rotation of exp(xi) @ T_cam_world
    t = R_pert @ t_cam_world + t_pert
    p_cam = W @ mu + t
    X, Y, Z = p_cam[0], p_cam[1], p_cam[2]
    inv_z = 1.0 / Z
    u = fx * X * inv_z + cx
    v = fy * Y * inv_z + cy

    R_gauss = _so3_exp(rot)
    M = R_gauss @ ca.diag(ca.exp(log_s))  # Sigma = M M^T
    Jp = ca.vertcat(
        ca.horzcat(fx * inv_z, 0, -fx * X * inv_z * inv_z),
        ca.horzcat(0, fy * inv_z, -fy * Y * inv_z * inv_z),
    )
    A = Jp @ W @ M  # (2, 3): Sigma_2d = A A^T + dilation I
    s_uu = ca.dot(A[0, :], A[0, :]) + dilation
    s_uv = ca.dot(A[0, :], A[1, :])
    s_vv = ca.dot(A[1, :], A[1, :]) + dilation
    det = s_uu * s_vv - s_uv * s_uv
    q = ca.vertcat(u, v, Z, s_vv / det, -s_uv / det, s_uu / det)
    cov2d = ca.vertcat(s_uu, s_uv, s_vv)
    dq = ca.jacobian(q, ca.vertcat(g, xi))
    return g, c, q, cov2d, dq


def _kernel_outputs(at_zero_xi: bool) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """``(g, c, q, cov2d, dq_flat)``: the symbolic inputs, outputs and the flattened Jacobian,
    ``dq_flat`` (90,) being ``dq`` (6, 15) row-major (the column-major vec of ``dq^T``).
    ``at_zero_xi``: ``xi = 0`` substituted after differentiation (the ``xi`` entries of ``c`` are
    then ignored; the Jacobian's pose columns are still those at ``xi = 0``)."""
    g, c, q, cov2d, dq = _projection_expressions()
    if at_zero_xi:
        xi, zero = c[12:18], ca.SX.zeros(6)
        q, cov2d, dq = ca.substitute(q, xi, zero), ca.substitute(cov2d, xi, zero), ca.substitute(dq, xi, zero)
    return g, c, q, cov2d, ca.densify(ca.reshape(dq.T, N_OUT * N_DIFF, 1))


@lru_cache(maxsize=8)
def _base_functions(jit: bool, at_zero_xi: bool = False) -> tuple[ca.Function, ca.Function, bool]:
    """Forward ``(g, c) -> (q, cov2d)`` and Jacobian ``(g, c) -> (q, cov2d, dq_flat)`` functions
    (:func:`_kernel_outputs`), and whether they are compiled."""
    g, c, q, cov2d, dq_flat = _kernel_outputs(at_zero_xi)
    opts: dict = {}
    if jit:
        # casadi writes its C file and objects to the working directory unless told otherwise;
        # the folder goes at exit (casadi's own clean-up would race with it and warn)
        tmp = Path(tempfile.mkdtemp(prefix="lsq_calib_casadi_"))
        atexit.register(shutil.rmtree, tmp, ignore_errors=True)
        opts = {"jit": True, "compiler": "shell", "jit_name": "gauss_proj", "jit_temp_suffix": True, "jit_cleanup": False,
                "jit_options": {"flags": ["-O2"], "verbose": False, "directory": str(tmp), "cleanup": False}}
    try:
        suffix = "_xi0" if at_zero_xi else ""
        f_fwd = ca.Function("gauss_proj" + suffix, [g, c], [q, cov2d], opts)
        f_jac = ca.Function("gauss_proj_jac" + suffix, [g, c], [q, cov2d, dq_flat], opts)
        if jit:  # force compilation now, so a failure falls back here and not mid-render
            f_jac(np.zeros(N_GAUSS_IN), np.r_[np.eye(3).ravel(), np.zeros(9), 1, 1, 0, 0, 0.3])
    except Exception as exc:  # noqa: BLE001 - any compiler failure: use the VM
        log.warning("casadi JIT compilation failed (%s); using the casadi virtual machine", exc)
        return _base_functions(False, at_zero_xi)
    return f_fwd, f_jac, jit


@dataclass(frozen=True)
class Projection:
    """Projected Gaussians (all arrays over the G projected Gaussians).

    Attributes
    ----------
    uv : (G, 2) pixel of the mean.
    depth : (G,) camera z of the mean, m.
    conic : (G, 3) inverse image covariance ``(a, b, c)`` of ``[[a, b], [b, c]]``, 1/px^2.
    cov2d : (G, 3) image covariance ``(s_uu, s_uv, s_vv)``, px^2 (dilation included).
    jacobian : (G, 6, 15) ``d[u, v, depth, conic] / d[mean, log_scale, rotation, rho, phi]``
        (pose columns for a left perturbation of ``T_cam_world``), or ``None``.
    """

    uv: np.ndarray
    depth: np.ndarray
    conic: np.ndarray
    cov2d: np.ndarray
    jacobian: np.ndarray | None


#: C driver appended to casadi's generated code: evaluates one generated function for the
#: Gaussians ``rows[lo:hi]`` (``lo:hi`` when ``rows`` is NULL) of the (G, 3) inputs, writing
#: output ``k`` of the call to uv (K, 2), depth (K,), conic (K, 3), cov2d (K, 3) and, for the
#: Jacobian function, jac (K, 6, 15) row-major.
_DRIVER_C = """
#define LSQ_DRIVER(NAME, N_RES, SZ_ARG, SZ_RES, SZ_IW, SZ_W) \\
void NAME##_rows(const casadi_real* means, const casadi_real* log_scales, const casadi_real* rotations, \\
                 const long long* rows, const casadi_real* cam, casadi_real* uv, casadi_real* depth, \\
                 casadi_real* conic, casadi_real* cov2d, casadi_real* jac, long long lo, long long hi) { \\
  const casadi_real* arg[SZ_ARG]; casadi_real* res[SZ_RES]; casadi_int iw[SZ_IW + 1]; casadi_real w[SZ_W + 1]; \\
  casadi_real g[9], q[6]; long long k, r; int j; \\
  arg[0] = g; arg[1] = cam; res[0] = q; \\
  for (k = lo; k < hi; ++k) { \\
    r = rows ? rows[k] : k; \\
    for (j = 0; j < 3; ++j) { g[j] = means[3 * r + j]; g[3 + j] = log_scales[3 * r + j]; g[6 + j] = rotations[3 * r + j]; } \\
    res[1] = cov2d + 3 * k; \\
    if (N_RES > 2) res[2] = jac + 90 * k; \\
    NAME(arg, res, iw, w, 0); \\
    uv[2 * k] = q[0]; uv[2 * k + 1] = q[1]; depth[k] = q[2]; \\
    conic[3 * k] = q[3]; conic[3 * k + 1] = q[4]; conic[3 * k + 2] = q[5]; \\
  } \\
}
"""


class _NativeKernel:
    """The ``xi = 0`` projection functions as C generated by casadi, compiled once per process and
    called through ctypes over contiguous ranges of Gaussians in ``n_threads`` Python threads
    (ctypes releases the GIL). Values are those of the casadi-evaluated functions to the last
    bit; it skips casadi's per-call map machinery and the input and output copies, and uses
    every core."""

    def __init__(self, library: ctypes.CDLL) -> None:
        self._fwd = library.lsq_proj_fwd_rows
        self._jac = library.lsq_proj_jac_rows
        for f in (self._fwd, self._jac):
            f.argtypes = [ctypes.c_void_p] * 10 + [ctypes.c_longlong, ctypes.c_longlong]
            f.restype = None
        self._pools: dict[int, ThreadPoolExecutor] = {}
        os.register_at_fork(after_in_child=self._pools.clear)  # a forked child has none of the threads

    def project(self, means: np.ndarray, log_scales: np.ndarray, rotations: np.ndarray, rows: np.ndarray | None,
                cam: np.ndarray, want_jacobians: bool, n_threads: int) -> Projection:
        inputs = [np.ascontiguousarray(a, dtype=float) for a in (means, log_scales, rotations)]
        if any(a.ndim != 2 or a.shape[1] != 3 or a.shape[0] != inputs[0].shape[0] for a in inputs):
            raise ConfigError("means, log_scales and rotations must be (G, 3) arrays of one length")
        index = None if rows is None else np.ascontiguousarray(rows, dtype=np.int64)
        if index is not None and index.size and (index.min() < 0 or index.max() >= inputs[0].shape[0]):
            raise ConfigError("projection rows outside the Gaussians")
        K = inputs[0].shape[0] if index is None else index.size
        cam = np.ascontiguousarray(cam, dtype=float)
        uv, depth, conic, cov2d = np.empty((K, 2)), np.empty(K), np.empty((K, 3)), np.empty((K, 3))
        jac = np.empty((K, N_OUT, N_DIFF)) if want_jacobians else None
        f = self._jac if want_jacobians else self._fwd
        ptrs = [a.ctypes.data for a in inputs] + [None if index is None else index.ctypes.data, cam.ctypes.data] + \
               [a.ctypes.data for a in (uv, depth, conic, cov2d)] + [None if jac is None else jac.ctypes.data]
        # contiguous ranges of Gaussians, one per thread; each thread writes its own rows only
        n_parts = max(1, min(n_threads, K // 256))
        cuts = [K * k // n_parts for k in range(n_parts + 1)]
        if n_parts == 1:
            f(*ptrs, 0, K)
        else:
            pool = self._pools.get(n_parts)
            if pool is None:
                pool = self._pools[n_parts] = ThreadPoolExecutor(n_parts - 1, thread_name_prefix="lsq_proj")
            futures = [pool.submit(f, *ptrs, cuts[k], cuts[k + 1]) for k in range(1, n_parts)]
            f(*ptrs, cuts[0], cuts[1])
            for future in futures:
                future.result()
        return Projection(uv=uv, depth=depth, conic=conic, cov2d=cov2d, jacobian=jac)


@lru_cache(maxsize=1)
def _native_kernel() -> _NativeKernel | None:
    """Generate, compile (the system C compiler, ``$CC`` or ``cc``) and load the native kernel;
    ``None`` (and a warning) when that fails: casadi's own evaluation is used instead."""
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        log.warning("no C compiler found (cc, gcc or $CC): the projection runs in casadi's evaluator")
        return None
    try:
        tmp = Path(tempfile.mkdtemp(prefix="lsq_calib_proj_"))
        atexit.register(shutil.rmtree, tmp, ignore_errors=True)
        g, c, q, cov2d, dq_flat = _kernel_outputs(at_zero_xi=True)
        functions = [ca.Function("lsq_proj_fwd", [g, c], [q, cov2d]),
                     ca.Function("lsq_proj_jac", [g, c], [q, cov2d, dq_flat])]
        gen = ca.CodeGenerator("lsq_proj.c", {"with_header": False})
        for f in functions:
            gen.add(f)
        gen.generate(str(tmp) + os.sep)
        source = tmp / "lsq_proj.c"
        drivers = "".join(f"LSQ_DRIVER({f.name()}, {f.n_out()}, {f.sz_arg()}, {f.sz_res()}, {f.sz_iw()}, {f.sz_w()})\n"
                          for f in functions)
        source.write_text(source.read_text() + _DRIVER_C + drivers)
        library = tmp / "lsq_proj.so"
        subprocess.run([compiler, "-O2", "-shared", "-fPIC", "-o", str(library), str(source)], check=True,
                       capture_output=True, text=True)
        return _NativeKernel(ctypes.CDLL(str(library)))
    except (OSError, subprocess.CalledProcessError, RuntimeError) as exc:
        detail = exc.stderr.strip().splitlines()[-1:] if isinstance(exc, subprocess.CalledProcessError) else [str(exc)]
        log.warning("compiling the projection kernel failed (%s): it runs in casadi's evaluator", (detail or ["?"])[0])
        return None


class ProjectionKernel:
    """Evaluates the symbolic projection over many Gaussians (``casadi.Function.map``).

    Parameters
    ----------
    jit : compile the kernel to C with the system compiler (falls back to the casadi VM).
    n_threads : threads over the Gaussians: Python threads over row ranges of the generated C
        (``jit=True``), casadi's ``"thread"`` map for its virtual machine; casadi's own compiled
        code runs serially (measured: neither its thread map nor Python threads, which its call
        does not release the GIL for, are faster); 1 is serial.
    """

    def __init__(self, jit: bool = True, n_threads: int = 2) -> None:
        if n_threads < 1:
            raise ConfigError(f"n_threads must be >= 1, got {n_threads}")
        self.jit = jit
        self.n_threads = n_threads
        self._native = _native_kernel() if jit else None
        # casadi's functions, built when first asked for: (jacobian, at_zero_xi) -> (function, compiled)
        self._base: dict[tuple[bool, bool], tuple[ca.Function, bool]] = {}
        self._maps: dict[tuple[bool, bool, int], ca.Function] = {}

    #: Gaussians per mapped evaluation. casadi's ``map`` costs time linear in its size to build, so
    #: two fixed sizes are built once and inputs are padded to a multiple of the small one.
    CHUNK_LARGE = 4096
    CHUNK_SMALL = 128

    def _mapped(self, jacobian: bool, at_zero_xi: bool, n: int) -> ca.Function:
        key = (jacobian, at_zero_xi, n)
        f = self._maps.get(key)
        if f is None:
            if (jacobian, at_zero_xi) not in self._base:
                f_fwd, f_jac, compiled = _base_functions(self.jit, at_zero_xi)
                self._base[False, at_zero_xi], self._base[True, at_zero_xi] = (f_fwd, compiled), (f_jac, compiled)
            base, compiled = self._base[jacobian, at_zero_xi]
            # the virtual machine gains from casadi's thread map, compiled code does not
            use_threads = self.n_threads > 1 and not compiled
            f = base.map(n, "thread", self.n_threads) if use_threads else base.map(n, "serial")
            self._maps[key] = f
        return f

    def _evaluate(self, jacobian: bool, at_zero_xi: bool, g: np.ndarray, cam: np.ndarray,
                  outs: list[np.ndarray]) -> None:
        """Evaluate over the rows of ``g`` (Gp, 9), Gp a multiple of CHUNK_SMALL, into ``outs``."""
        Gp = g.shape[0]
        n_cam = min(Gp, self.CHUNK_LARGE)
        c = np.ascontiguousarray(np.broadcast_to(cam, (n_cam, N_CAM_IN)))
        off = 0
        while off < Gp:
            n = self.CHUNK_LARGE if Gp - off >= self.CHUNK_LARGE else self.CHUNK_SMALL
            # evaluate into numpy memory: casadi's DM conversion of big outputs costs more than the kernel
            # casadi's generated stubs want an explicit byte size (the binding takes it from the
            # buffer), and numpy's stubs for Python < 3.12 do not declare the buffer protocol
            buf, evaluate = self._mapped(jacobian, at_zero_xi, n).buffer()
            buf.set_arg(0, memoryview(g[off:off + n]))  # type: ignore[call-arg,arg-type]
            buf.set_arg(1, memoryview(c[:n]))  # type: ignore[call-arg,arg-type]
            for k, out in enumerate(outs):
                buf.set_res(k, memoryview(out[off:off + n]))  # type: ignore[call-arg,arg-type]
            evaluate()
            off += n

    @staticmethod
    def camera_vector(T_cam_world: np.ndarray, camera: Camera, dilation: float, xi: np.ndarray | None = None) -> np.ndarray:
        """The kernel's shared input (23,): ``R`` row-major, ``t``, ``xi``, ``fx, fy, cx, cy``, dilation."""
        T = np.asarray(T_cam_world, dtype=float)
        xi = np.zeros(6) if xi is None else np.asarray(xi, dtype=float)
        return np.r_[T[:3, :3].ravel(), T[:3, 3], xi, camera.fx, camera.fy, camera.cx, camera.cy, float(dilation)]

    def project(
        self,
        means: np.ndarray,
        log_scales: np.ndarray,
        rotations: np.ndarray,
        T_cam_world: np.ndarray,
        camera: Camera,
        dilation: float = 0.3,
        want_jacobians: bool = False,
        xi: np.ndarray | None = None,
        rows: np.ndarray | None = None,
    ) -> Projection:
        """Project G Gaussians (or the Gaussians ``rows`` of the arrays).

        Parameters
        ----------
        means : (G, 3) world, m.
        log_scales : (G, 3) log m.
        rotations : (G, 3) axis-angle of ``world_R_gaussian``, rad.
        T_cam_world : (4, 4) camera pose.
        camera : undistorted pinhole camera.
        dilation : added to the image covariance diagonal, px^2 (anti-aliasing, conditioning).
        want_jacobians : also return the (G, 6, 15) Jacobian.
        xi : optional left perturbation (6,) of the pose (tests); zero by default.
        rows : (K,) indices of the Gaussians to project, in the order of the outputs; all when ``None``.
        """
        G = int(np.shape(means)[0]) if rows is None else int(np.size(rows))
        cam = self.camera_vector(T_cam_world, camera, dilation, xi)
        if G == 0:
            z = np.zeros((0,))
            return Projection(np.zeros((0, 2)), z, np.zeros((0, 3)), np.zeros((0, 3)),
                              np.zeros((0, N_OUT, N_DIFF)) if want_jacobians else None)
        if xi is None and self._native is not None:
            return self._native.project(means, log_scales, rotations, rows, cam, want_jacobians, self.n_threads)
        if rows is not None:
            means, log_scales, rotations = means[rows], log_scales[rows], rotations[rows]
        # casadi is column-major: a (9, G) casadi matrix is a C-ordered numpy (G, 9) array.
        Gp = -(-G // self.CHUNK_SMALL) * self.CHUNK_SMALL
        g = np.zeros((Gp, N_GAUSS_IN))
        g[:G, 0:3] = means
        g[:G, 3:6] = log_scales
        g[:G, 6:9] = rotations
        g[G:, 2] = 1.0  # padding rows (their results are dropped)
        q = np.empty((Gp, N_OUT))
        cov2d = np.empty((Gp, 3))
        outs = [q, cov2d]
        if want_jacobians:
            jac_flat = np.empty((Gp, N_OUT * N_DIFF))
            outs.append(jac_flat)
        self._evaluate(want_jacobians, xi is None, g, cam, outs)
        q, cov2d = q[:G], cov2d[:G]
        jac = None
        if want_jacobians:
            jac = jac_flat[:G].reshape(G, N_OUT, N_DIFF)
        return Projection(
            uv=np.ascontiguousarray(q[:, 0:2]),
            depth=np.ascontiguousarray(q[:, 2]),
            conic=np.ascontiguousarray(q[:, 3:6]),
            cov2d=np.ascontiguousarray(cov2d),
            jacobian=jac,
        )


@lru_cache(maxsize=8)
def get_kernel(jit: bool = True, n_threads: int = 2) -> ProjectionKernel:
    """Shared kernel instance (building and compiling it takes a second or two)."""
    return ProjectionKernel(jit=jit, n_threads=n_threads)
