"""The fused neuron update as a tiny C kernel (built once with the system C compiler, loaded
with ctypes; no torch headers). Falls back to the eager torch update when no compiler works.

One pass per population and timestep computes, per neuron and in int64 (no overflow: every
term is below 2**40):
``a = sum_g shift(A_g, e_g)``, ``u = wrap24(decay(u, fu) + 64 a)``,
``v' = decay(v, fv) + u + b - theta * s_prev`` (subtract), ``v = clamp(v', +-(2**23 - 1))``,
``s = v > theta``, pre-reset readout, zero reset, and the counts (spikes per pixel,
saturations, wraps). Identical to :mod:`.reference` term by term.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

SOURCE = r"""
#include <stdint.h>
#include <stdlib.h>
typedef int64_t i64;
/* sign(x) * ((|x| * f) >> 12), branch-free */
static inline i64 dcy(i64 x, i64 f) {
    i64 sg = x >> 63, ax = (x ^ sg) - sg, r = (ax * f) >> 12;
    return (r ^ sg) - sg;
}

/* A_f: float32 group outputs (integer-valued, |x| < 2**24), A_i: int32 group outputs.
   Rows of C channels are processed in two simple (vectorizable) loops: the synaptic input
   a = sum_g shift(A_g, e_g) into a row buffer, then the neuron update. */
void lif_step(i64 npix, i64 C, int nf, const float **A_f, const int32_t *exp_f,
              int ni, const int32_t **A_i, const int32_t *exp_i,
              const int32_t *u_in, int32_t *u_out, int32_t *v, const int8_t *s_prev,
              int8_t *s_out, const i64 *theta, const i64 *bias, i64 fu, i64 fv,
              int subtract, int zero_reset, int32_t *vmem, int32_t *pix_count, i64 *stats,
              int nthreads)
{
    const i64 VMAX = ((i64)1 << 23) - 1, H = (i64)1 << 23, M = ((i64)1 << 24) - 1;
    i64 n_sp = 0, n_sat = 0, n_wrap = 0;
    const int sub = subtract && s_prev;
    #pragma omp parallel num_threads(nthreads) reduction(+:n_sp,n_sat,n_wrap)
    {
        i64 *restrict a = (i64 *)malloc(sizeof(i64) * (C > 0 ? C : 1));
        int8_t *zrow = (int8_t *)calloc(C > 0 ? C : 1, 1);
        #pragma omp for schedule(static)
        for (i64 p = 0; p < npix; ++p) {
            const i64 base = p * C;
            for (i64 c = 0; c < C; ++c) a[c] = 0;
            for (int g = 0; g < nf; ++g) {
                const float *restrict src = A_f[g] + base;
                const int e = exp_f[g];
                if (e >= 0) { const i64 m = (i64)1 << e;
                    for (i64 c = 0; c < C; ++c) a[c] += (i64)src[c] * m; }
                else { const int r = -e;
                    for (i64 c = 0; c < C; ++c) a[c] += ((i64)src[c]) >> r; }
            }
            for (int g = 0; g < ni; ++g) {
                const int32_t *restrict src = A_i[g] + base;
                const int e = exp_i[g];
                if (e >= 0) { const i64 m = (i64)1 << e;
                    for (i64 c = 0; c < C; ++c) a[c] += (i64)src[c] * m; }
                else { const int r = -e;
                    for (i64 c = 0; c < C; ++c) a[c] += ((i64)src[c]) >> r; }
            }
            int32_t cnt = 0;
            i64 lsat = 0, lwrap = 0;
            int32_t *restrict vp = v + base;
            int8_t *restrict so = s_out + base;
            const int8_t *restrict sp = sub ? s_prev + base : zrow;
            if (!u_in && !u_out && !vmem) {
                /* hot path (du = 4095, no readout): branch-free, vectorized */
                for (i64 c = 0; c < C; ++c) {
                    const i64 pu = a[c] * 64;
                    const i64 uu = ((pu + H) & M) - H;
                    lwrap += (uu != pu);
                    const i64 pv = dcy(vp[c], fv) + uu + bias[c] - theta[c] * (i64)sp[c];
                    i64 vv = pv > VMAX ? VMAX : pv;
                    vv = vv < -VMAX ? -VMAX : vv;
                    lsat += (vv != pv);
                    const int32_t s = vv > theta[c];
                    vp[c] = (int32_t)((s & zero_reset) ? 0 : vv);
                    so[c] = (int8_t)s;
                    cnt += s;
                }
            } else {
                for (i64 c = 0; c < C; ++c) {
                    i64 pu = a[c] * 64;
                    if (u_in) pu += dcy(u_in[base + c], fu);
                    const i64 uu = ((pu + H) & M) - H;
                    lwrap += (uu != pu);
                    if (u_out) u_out[base + c] = (int32_t)uu;
                    const i64 pv = dcy(vp[c], fv) + uu + bias[c] - theta[c] * (i64)sp[c];
                    i64 vv = pv > VMAX ? VMAX : pv;
                    vv = vv < -VMAX ? -VMAX : vv;
                    lsat += (vv != pv);
                    const int32_t s = vv > theta[c];
                    if (vmem) vmem[base + c] = (int32_t)vv;
                    vp[c] = (int32_t)((s & zero_reset) ? 0 : vv);
                    so[c] = (int8_t)s;
                    cnt += s;
                }
            }
            pix_count[p] = cnt;
            n_sp += cnt; n_sat += lsat; n_wrap += lwrap;
        }
        free(a);
        free(zrow);
    }
    stats[0] += n_sp; stats[1] += n_sat; stats[2] += n_wrap;
}

/* 32-bit hot path: du = 4095 (no u state), no readout, and the population's bound
   |64 a| + 2^23 < 2^31 (checked by the caller). decay in int32: with |x| = hi*4096 + lo,
   (|x| f) >> 12 = hi f + ((lo f) >> 12) exactly, every term below 2^24. */
static inline int32_t dcy32(int32_t x, int32_t f) {
    const int32_t sg = x >> 31, ax = (x ^ sg) - sg;
    const int32_t r = (ax >> 12) * f + (((ax & 4095) * f) >> 12);
    return (r ^ sg) - sg;
}

void lif_step32(i64 npix, i64 C, int nf, const float **A_f, const int32_t *exp_f,
                int ni, const int32_t **A_i, const int32_t *exp_i,
                int nph, const float **A_ph, const int32_t *exp_ph, const int32_t *k_ph,
                i64 Hout, i64 Wout,
                int32_t *v, const int8_t *s_prev, int8_t *s_out, const int32_t *theta,
                const int32_t *bias, int32_t fv, int subtract, int zero_reset,
                int32_t *pix_count, i64 *stats, int nthreads)
{
    /* Work in chunks of P whole pixels (P*C >= CHUNK elements when C is small) so that the
       vector loops run over long flat ranges whatever C is; theta and bias are tiled to the
       chunk length once. Per-pixel spike counts are summed from the chunk's int8 spikes.
       Phase inputs (a transposed convolution whose stride equals its kernel kh x kw, given as
       its kh*kw per-tap outputs [B, Hout/kh, Wout/kw, C], k_ph = kh, kw per group): output
       pixel (oh, ow) reads tap (oh % kh, ow % kw) at (oh / kh, ow / kw). */
    const int32_t VMAX = (1 << 23) - 1, H = 1 << 23, M = (1 << 24) - 1;
    const i64 CHUNK = 1024;
    const i64 P = C >= CHUNK ? 1 : (CHUNK + C - 1) / C, L = P * C;
    const i64 nchunks = (npix + P - 1) / P;
    i64 n_sp = 0, n_sat = 0, n_wrap = 0;
    const int sub = subtract && s_prev;
    int32_t *th = (int32_t *)malloc(sizeof(int32_t) * L);
    int32_t *bi = (int32_t *)malloc(sizeof(int32_t) * L);
    for (i64 i = 0; i < L; ++i) { th[i] = theta[i % C]; bi[i] = bias[i % C]; }
    #pragma omp parallel num_threads(nthreads) reduction(+:n_sp,n_sat,n_wrap)
    {
        int32_t *restrict a = (int32_t *)malloc(sizeof(int32_t) * L);
        int8_t *zrow = (int8_t *)calloc(L, 1);
        #pragma omp for schedule(static)
        for (i64 k = 0; k < nchunks; ++k) {
            const i64 p0 = k * P, np_ = (p0 + P <= npix) ? P : npix - p0;
            const i64 base = p0 * C, n = np_ * C;
            for (i64 i = 0; i < n; ++i) a[i] = 0;
            for (int g = 0; g < nf; ++g) {
                const float *restrict src = A_f[g] + base;
                const int e = exp_f[g];
                if (e >= 0) { const int32_t m = 1 << e;
                    for (i64 i = 0; i < n; ++i) a[i] += (int32_t)src[i] * m; }
                else { const int r = -e;
                    for (i64 i = 0; i < n; ++i) a[i] += ((int32_t)src[i]) >> r; }
            }
            for (int g = 0; g < ni; ++g) {
                const int32_t *restrict src = A_i[g] + base;
                const int e = exp_i[g];
                if (e >= 0) { const int32_t m = 1 << e;
                    for (i64 i = 0; i < n; ++i) a[i] += src[i] * m; }
                else { const int r = -e;
                    for (i64 i = 0; i < n; ++i) a[i] += src[i] >> r; }
            }
            for (int g = 0, off = 0; g < nph; off += k_ph[2 * g] * k_ph[2 * g + 1], ++g) {
                const i64 kh = k_ph[2 * g], kw = k_ph[2 * g + 1];
                const i64 Hin = Hout / kh, Win = Wout / kw;
                const int e = exp_ph[g];
                for (i64 j = 0; j < np_; ++j) {
                    const i64 q = p0 + j, ow = q % Wout, t = q / Wout, oh = t % Hout,
                              b = t / Hout;
                    const float *restrict src = A_ph[off + (oh % kh) * kw + ow % kw]
                        + ((b * Hin + oh / kh) * Win + ow / kw) * C;
                    int32_t *restrict aj = a + j * C;
                    if (e >= 0) { const int32_t m = 1 << e;
                        for (i64 c = 0; c < C; ++c) aj[c] += (int32_t)src[c] * m; }
                    else { const int r = -e;
                        for (i64 c = 0; c < C; ++c) aj[c] += ((int32_t)src[c]) >> r; }
                }
            }
            int32_t lsat = 0, lwrap = 0;
            int32_t *restrict vp = v + base;
            int8_t *restrict so = s_out + base;
            const int8_t *restrict sp = sub ? s_prev + base : zrow;
            for (i64 i = 0; i < n; ++i) {
                const int32_t pu = a[i] * 64;
                const int32_t uu = ((pu + H) & M) - H;
                lwrap += (uu != pu);
                const int32_t pv = dcy32(vp[i], fv) + uu + bi[i] - th[i] * (int32_t)sp[i];
                int32_t vv = pv > VMAX ? VMAX : pv;
                vv = vv < -VMAX ? -VMAX : vv;
                lsat += (vv != pv);
                const int32_t s = vv > th[i];
                vp[i] = (s & zero_reset) ? 0 : vv;
                so[i] = (int8_t)s;
            }
            i64 csum = 0;
            for (i64 j = 0; j < np_; ++j) {
                int32_t cnt = 0;
                const int8_t *restrict sj = so + j * C;
                for (i64 c = 0; c < C; ++c) cnt += sj[c];
                pix_count[p0 + j] = cnt;
                csum += cnt;
            }
            n_sp += csum; n_sat += lsat; n_wrap += lwrap;
        }
        free(a);
        free(zrow);
    }
    free(th); free(bi);
    stats[0] += n_sp; stats[1] += n_sat; stats[2] += n_wrap;
}
"""

_LIB = None
_TRIED = False


def _cache_dir() -> Path:
    """Built kernels live in the user's cache (XDG base directory convention)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")) / "nircompile"


def _dlopen_passive(so: Path):
    """Load the kernel with its OpenMP runtime in passive wait mode. torch ships its own
    libgomp; two active runtimes spin-wait against each other after every parallel region
    (measured here: a 320x320 detector step 1.09 s -> 0.24 s). The variable is read when the
    runtime initializes (at this dlopen) and restored afterwards."""
    old = os.environ.get("OMP_WAIT_POLICY")
    os.environ["OMP_WAIT_POLICY"] = old or "passive"
    try:
        return ctypes.CDLL(str(so))
    finally:
        if old is None:
            os.environ.pop("OMP_WAIT_POLICY", None)


def load():
    """The ctypes library, or None when it cannot be built (then the torch path is used)."""
    global _LIB, _TRIED
    if _TRIED:
        return _LIB
    _TRIED = True
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        return None
    lib = None
    for flags in (["-O3", "-march=native", "-fopenmp", "-shared", "-fPIC", "-std=c99"],
                  ["-O2", "-fopenmp", "-shared", "-fPIC", "-std=c99"]):
        key = hashlib.sha256((SOURCE + " ".join(flags) + cc).encode()).hexdigest()[:16]
        d = _cache_dir()
        so = d / f"lif_{key}.so"
        try:
            if not so.exists():
                d.mkdir(parents=True, exist_ok=True)
                with tempfile.TemporaryDirectory(dir=d) as tmp:
                    src = Path(tmp) / "lif.c"
                    src.write_text(SOURCE)
                    out = Path(tmp) / "lif.so"
                    subprocess.run([cc, *flags, str(src), "-o", str(out)], check=True,
                                   capture_output=True, timeout=120)
                    os.replace(out, so)
            lib = _dlopen_passive(so)
            break
        except (OSError, subprocess.SubprocessError):
            continue
    if lib is None:
        return None
    f = lib.lif_step
    P, I64, I = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    f.argtypes = [I64, I64, I, P, P, I, P, P, P, P, P, P, P, P, P, I64, I64, I, I, P, P, P, I]
    f.restype = None
    f32 = lib.lif_step32
    f32.argtypes = [I64, I64, I, P, P, I, P, P, I, P, P, P, I64, I64,
                    P, P, P, P, P, I, I, I, P, P, I]
    f32.restype = None
    _LIB = lib
    return lib
