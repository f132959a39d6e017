"""Compiled inner loops of the co-simulation master: the FMU calls of one right-hand side and
the bordered-banded LU of the Newton matrices, each one C call instead of dozens of ctypes and
numpy calls (measured on components.yaml, 390 states: RHS 76 -> ~25 us, of which ~20 us are
the FMUs' own evaluation; an LU pair 480 -> ~20 us; a solve 50-80 -> ~5 us).

The C source below is compiled with the system C compiler at first use into a cache folder
keyed by the hash of the source (``$LAPCAM_CACHE`` or ``~/.cache/lapcam``); the FMI functions
are called through the function pointers fmpy already resolved (no second dlopen); the band
LU is LAPACK's unblocked algorithm written out (module C source). When no compiler is
available, :func:`library` returns None and the callers keep their Python paths (same
results to rounding, slower).
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import subprocess
import tempfile
from ctypes import POINTER, c_double, c_int, c_uint32, c_void_p
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

SOURCE = r"""
#include <stdint.h>
#include <stddef.h>
#include <string.h>
#include <complex.h>
#include <math.h>
#include <stdlib.h>

/* ---- FMI 3 calls of one right-hand side ------------------------------------------------ */
typedef int (*setTime_t)(void*, double);
typedef int (*setX_t)(void*, const double*, size_t);
typedef int (*getDx_t)(void*, double*, size_t);
typedef int (*getF_t)(void*, const uint32_t*, size_t, double*, size_t);
typedef int (*setF_t)(void*, const uint32_t*, size_t, const double*, size_t);

typedef struct {
    int nf;
    void **inst, **setTime, **setX, **getDx, **get, **set;
    const int *a, *n;
    int *err;            /* [what, fmu, status] of the first failing call */
} Fmus;

typedef struct {
    int nops;
    const int *kind, *fmu, *nvr, *vr_off, *slot_off;  /* kind 0 set, 1 get */
    const uint32_t *vrs;
    const int *slots;
    const int *term_off;  /* per row (indexed like slots): terms [term_off[r], term_off[r+1]) */
    const int *term_src;
    const double *term_coef, *row_const;
    double *buf;
} Ops;

#define FAIL(w, k, s) do { F->err[0] = (w); F->err[1] = (k); F->err[2] = (s); return (s); } while (0)

int lc_set_states(const Fmus *F, double t, const double *x) {
    for (int k = 0; k < F->nf; k++) {
        int s = ((setTime_t)F->setTime[k])(F->inst[k], t);
        if (s > 1) FAIL(1, k, s);
        if (F->n[k]) {
            s = ((setX_t)F->setX[k])(F->inst[k], x + F->a[k], (size_t)F->n[k]);
            if (s > 1) FAIL(2, k, s);
        }
    }
    return 0;
}

int lc_run_ops(const Fmus *F, const Ops *O, double *sig) {
    for (int o = 0; o < O->nops; o++) {
        int k = O->fmu[o], nv = O->nvr[o];
        const uint32_t *vr = O->vrs + O->vr_off[o];
        const int *sl = O->slots + O->slot_off[o];
        double *buf = O->buf;
        if (O->kind[o] == 0) {
            for (int r = 0; r < nv; r++) {
                int row = O->slot_off[o] + r;
                double v = O->row_const[row];
                for (int q = O->term_off[row]; q < O->term_off[row + 1]; q++)
                    v += O->term_coef[q] * sig[O->term_src[q]];
                buf[r] = v;
            }
            for (int r = 0; r < nv; r++) sig[sl[r]] = buf[r];
            int s = ((setF_t)F->set[k])(F->inst[k], vr, (size_t)nv, buf, (size_t)nv);
            if (s > 1) FAIL(3, k, s);
        } else {
            int s = ((getF_t)F->get[k])(F->inst[k], vr, (size_t)nv, buf, (size_t)nv);
            if (s > 1) FAIL(4, k, s);
            for (int r = 0; r < nv; r++) sig[sl[r]] = buf[r];
        }
    }
    return 0;
}

int lc_get_dx(const Fmus *F, double *dx) {
    for (int k = 0; k < F->nf; k++) {
        if (!F->n[k]) continue;
        int s = ((getDx_t)F->getDx[k])(F->inst[k], dx + F->a[k], (size_t)F->n[k]);
        if (s > 1) FAIL(5, k, s);
    }
    return 0;
}

/* states -> inputs/outputs (ops) -> derivatives; dx may be NULL (signals only) */
int lc_rhs(const Fmus *F, const Ops *O, double t, const double *x, double *sig, double *dx) {
    int s = lc_set_states(F, t, x);
    if (s) return s;
    s = lc_run_ops(F, O, sig);
    if (s) return s;
    return dx ? lc_get_dx(F, dx) : 0;
}

/* ---- bordered-banded LU of sigma I - J (see cosim/linalg.py) ------------------------
   The band LU with partial pivoting is LAPACK's dgbtf2/dgbtrs written out: with kl = ku = 3
   the BLAS level-2 calls LAPACK makes per column cost more than the arithmetic. Band storage
   as LAPACK's: A(i, j) at ab[kl + ku + i - j + ld j], ld = 2 kl + ku + 1. */
typedef struct {
    int n, nI, nB, kl, ku;
    const int *pI, *pB;
    int nband; const int *band_r, *band_c; const double *band_v;  /* ab row, column, J */
    int nIB; const int *IB_r, *IB_c; const double *IB_v;
    int nBI; const int *BI_r, *BI_c; const double *BI_v;
    int nBB; const int *BB_r, *BB_c; const double *BB_v;
} Band;

/* storage of one factorization (caller-allocated; complex arrays as interleaved pairs) */
typedef struct {
    void *ab; int *piv;      /* (2kl+ku+1) x nI, Fortran order */
    void *X;                 /* nI x nB, Fortran order: A_II^-1 A_IB */
    void *BI;                /* nB x nI, C order */
    void *S; int *pivS;      /* nB x nB, Fortran order */
    void *work;              /* n */
} Fac;

#define DEFINE_BAND(SUF, T, ABS1)                                                              \
static int band_lu_##SUF(int n, int kl, int ku, T *ab, int *piv) {                            \
    int kv = kl + ku, ld = 2 * kl + ku + 1, ju = 0, info = 0;                                 \
    for (int j = 0; j < n; j++) {                                                              \
        T *col = ab + (size_t)ld * j;                                                          \
        int km = kl < n - 1 - j ? kl : n - 1 - j, jp = 0;                                      \
        double big = ABS1(col[kv]);                                                            \
        for (int i = 1; i <= km; i++) if (ABS1(col[kv + i]) > big) { big = ABS1(col[kv + i]); jp = i; } \
        piv[j] = j + jp;                                                                       \
        if (big == 0.0) { if (!info) info = j + 1; continue; }                                \
        int last = j + ku + jp < n - 1 ? j + ku + jp : n - 1;                                  \
        if (last > ju) ju = last;                                                              \
        if (jp) for (int c = j; c <= ju; c++) {                                                \
            T *cc = ab + (size_t)ld * c + kv - c;                                              \
            T tmp = cc[j]; cc[j] = cc[j + jp]; cc[j + jp] = tmp;                               \
        }                                                                                      \
        if (km) {                                                                              \
            T r = 1.0 / col[kv];                                                               \
            for (int i = 1; i <= km; i++) col[kv + i] *= r;                                    \
            for (int c = j + 1; c <= ju; c++) {                                                \
                T *cc = ab + (size_t)ld * c + kv - c;                                          \
                T a = cc[j];                                                                   \
                if (a != 0) for (int i = 1; i <= km; i++) cc[j + i] -= col[kv + i] * a;       \
            }                                                                                  \
        }                                                                                      \
    }                                                                                          \
    return info;                                                                               \
}                                                                                              \
static void band_solve_##SUF(int n, int kl, int ku, const T *ab, const int *piv, T *b) {      \
    int kv = kl + ku, ld = 2 * kl + ku + 1;                                                    \
    for (int j = 0; j < n - 1; j++) {                                                          \
        int lm = kl < n - 1 - j ? kl : n - 1 - j, l = piv[j];                                  \
        if (l != j) { T tmp = b[l]; b[l] = b[j]; b[j] = tmp; }                                 \
        const T *col = ab + (size_t)ld * j + kv;                                               \
        T bj = b[j];                                                                           \
        if (bj != 0) for (int i = 1; i <= lm; i++) b[j + i] -= col[i] * bj;                   \
    }                                                                                          \
    for (int j = n - 1; j >= 0; j--) {                                                         \
        const T *cc = ab + (size_t)ld * j + kv - j;   /* cc[i] = A(i, j) */                    \
        T bj = b[j] / cc[j];                                                                   \
        b[j] = bj;                                                                             \
        int i0 = j - kv > 0 ? j - kv : 0;                                                      \
        if (bj != 0) for (int i = i0; i < j; i++) b[i] -= cc[i] * bj;                         \
    }                                                                                          \
}                                                                                              \
static int dense_lu_##SUF(int n, T *a, int *piv) {   /* Fortran order, partial pivoting */    \
    for (int j = 0; j < n; j++) {                                                              \
        int p = j; double big = ABS1(a[j + (size_t)n * j]);                                    \
        for (int i = j + 1; i < n; i++) if (ABS1(a[i + (size_t)n * j]) > big) { big = ABS1(a[i + (size_t)n * j]); p = i; } \
        piv[j] = p;                                                                            \
        if (big == 0.0) return j + 1;                                                          \
        if (p != j) for (int c = 0; c < n; c++) {                                              \
            T tmp = a[j + (size_t)n * c]; a[j + (size_t)n * c] = a[p + (size_t)n * c]; a[p + (size_t)n * c] = tmp; \
        }                                                                                      \
        T r = 1.0 / a[j + (size_t)n * j];                                                      \
        for (int i = j + 1; i < n; i++) a[i + (size_t)n * j] *= r;                             \
        for (int c = j + 1; c < n; c++) {                                                      \
            T f = a[j + (size_t)n * c];                                                        \
            for (int i = j + 1; i < n; i++) a[i + (size_t)n * c] -= a[i + (size_t)n * j] * f;  \
        }                                                                                      \
    }                                                                                          \
    return 0;                                                                                  \
}                                                                                              \
static void dense_solve_##SUF(int n, const T *a, const int *piv, T *b) {                      \
    /* the factorization swapped whole rows (L included): all swaps first, as dlaswp */      \
    for (int j = 0; j < n; j++)                                                                \
        if (piv[j] != j) { T tmp = b[j]; b[j] = b[piv[j]]; b[piv[j]] = tmp; }                  \
    for (int j = 0; j < n; j++)                                                                \
        for (int i = j + 1; i < n; i++) b[i] -= a[i + (size_t)n * j] * b[j];                   \
    for (int j = n - 1; j >= 0; j--) {                                                         \
        b[j] /= a[j + (size_t)n * j];                                                          \
        for (int i = 0; i < j; i++) b[i] -= a[i + (size_t)n * j] * b[j];                       \
    }                                                                                          \
}                                                                                              \
int lc_factor_##SUF(const Band *b, Fac *f, T sigma) {                                         \
    int nI = b->nI, nB = b->nB, kl = b->kl, ku = b->ku, ld = 2 * kl + ku + 1;                 \
    T *ab = (T*)f->ab, *X = (T*)f->X, *BI = (T*)f->BI, *S = (T*)f->S;                         \
    memset(ab, 0, sizeof(T) * (size_t)ld * nI);                                               \
    for (int q = 0; q < b->nband; q++) ab[b->band_r[q] + (size_t)ld * b->band_c[q]] = -b->band_v[q]; \
    for (int j = 0; j < nI; j++) ab[kl + ku + (size_t)ld * j] += sigma;                       \
    int info = band_lu_##SUF(nI, kl, ku, ab, f->piv);                                          \
    if (info) return info;                                                                     \
    if (!nB) return 0;                                                                         \
    /* the border's columns that the interior rows use: X is zero in the others */            \
    char used[nB];                                                                             \
    memset(used, 0, (size_t)nB);                                                               \
    for (int q = 0; q < b->nIB; q++) used[b->IB_c[q]] = 1;                                     \
    memset(X, 0, sizeof(T) * (size_t)nI * nB);                                                \
    for (int q = 0; q < b->nIB; q++) X[b->IB_r[q] + (size_t)nI * b->IB_c[q]] = -b->IB_v[q];   \
    for (int j = 0; j < nB; j++)                                                               \
        if (used[j]) band_solve_##SUF(nI, kl, ku, ab, f->piv, X + (size_t)nI * j);            \
    memset(BI, 0, sizeof(T) * (size_t)nB * nI);                                               \
    for (int q = 0; q < b->nBI; q++) BI[(size_t)nI * b->BI_r[q] + b->BI_c[q]] = -b->BI_v[q];  \
    memset(S, 0, sizeof(T) * (size_t)nB * nB);                                                \
    for (int q = 0; q < b->nBB; q++) S[b->BB_r[q] + (size_t)nB * b->BB_c[q]] = -b->BB_v[q];   \
    for (int i = 0; i < nB; i++) S[i + (size_t)nB * i] += sigma;                              \
    for (int j = 0; j < nB; j++)                                                               \
        for (int i = 0; i < nB && used[j]; i++) {                                              \
            T acc = 0;                                                                         \
            const T *bi = BI + (size_t)nI * i, *xj = X + (size_t)nI * j;                       \
            for (int m = 0; m < nI; m++) acc += bi[m] * xj[m];                                 \
            S[i + (size_t)nB * j] -= acc;                                                      \
        }                                                                                      \
    info = dense_lu_##SUF(nB, S, f->pivS);                                                     \
    return info ? -info : 0;                                                                   \
}                                                                                              \
void lc_solve_##SUF(const Band *b, const Fac *f, const T *rhs, T *x) {                        \
    int nI = b->nI, nB = b->nB;                                                                \
    T *y = (T*)f->work, *X = (T*)f->X, *BI = (T*)f->BI;                                       \
    for (int i = 0; i < nI; i++) y[i] = rhs[b->pI[i]];                                         \
    band_solve_##SUF(nI, b->kl, b->ku, (const T*)f->ab, f->piv, y);                            \
    if (nB) {                                                                                  \
        T xb[nB];                                                                              \
        char used[nB];                                                                         \
        memset(used, 0, (size_t)nB);                                                           \
        for (int q = 0; q < b->nIB; q++) used[b->IB_c[q]] = 1;                                 \
        for (int i = 0; i < nB; i++) {                                                         \
            T acc = rhs[b->pB[i]];                                                             \
            const T *bi = BI + (size_t)nI * i;                                                 \
            for (int m = 0; m < nI; m++) acc -= bi[m] * y[m];                                  \
            xb[i] = acc;                                                                       \
        }                                                                                      \
        dense_solve_##SUF(nB, (const T*)f->S, f->pivS, xb);                                    \
        for (int i = 0; i < nB; i++) x[b->pB[i]] = xb[i];                                      \
        for (int m = 0; m < nI; m++) {                                                         \
            T acc = y[m];                                                                      \
            for (int j = 0; j < nB; j++) if (used[j]) acc -= X[m + (size_t)nI * j] * xb[j];    \
            x[b->pI[m]] = acc;                                                                 \
        }                                                                                      \
    } else {                                                                                   \
        for (int m = 0; m < nI; m++) x[b->pI[m]] = y[m];                                       \
    }                                                                                          \
}

static double abs_real(double v) { return fabs(v); }
static double abs_cplx(double _Complex v) { return fabs(creal(v)) + fabs(cimag(v)); }
DEFINE_BAND(real, double, abs_real)
DEFINE_BAND(cplx, double _Complex, abs_cplx)

int lc_factor_complex_parts(const Band *b, Fac *f, double re, double im) {
    return lc_factor_cplx(b, f, re + im * I);
}

/* ---- simplified Newton on the Radau IIA collocation system (radau.Radau5._collocation) --
   coef: C[3], T[9], TI[9] (row-major), MU_REAL, Re MU_COMPLEX, Im MU_COMPLEX.
   work: 14 n doubles. out: n_iter, rate (NaN before one is known), faccon, evaluations.
   Returns 0 converged, 1 rate too slow, 2 dW not finite, 3 F not finite, 4 an FMI call
   failed (F->err), 5 no convergence in maxiter. */
static int lc_newton(const Fmus *F, const Ops *O, const Band *b, const Fac *LR, const Fac *LC,
              int n, double t, const double *y, double h, const double *Z0,
              const double *scale, const double *coef, const int *ext_slots, int n_ext,
              const double *ext_vals, double *sig, double *work, double newton_tol,
              double faccon, int maxiter, double giveup_rate, double *Z, double *out) {
    const double *Cc = coef, *T = coef + 3, *TI = coef + 12;
    double mr = coef[21] / h;
    double _Complex mc = (coef[22] + coef[23] * I) / h;
    double *x = work, *Fv = work + n, *W = work + 4 * n, *dW = work + 7 * n;
    double *fr = work + 10 * n, *dWr = work + 11 * n;
    double _Complex *fc = (double _Complex *)(work + 12 * n);
    double _Complex *dWc = (double _Complex *)malloc(sizeof(double _Complex) * (size_t)n);
    double dW_norm_old = -1.0, rate = NAN;
    int status = 5, k, evals = 0;
    if (!dWc) return 4;
    for (int i = 0; i < 3; i++)
        for (int m = 0; m < n; m++)
            W[i * n + m] = TI[3 * i] * Z0[m] + TI[3 * i + 1] * Z0[n + m] + TI[3 * i + 2] * Z0[2 * n + m];
    memcpy(Z, Z0, sizeof(double) * 3 * (size_t)n);
    for (k = 0; k < maxiter; k++) {
        for (int i = 0; i < 3; i++) {
            for (int e = 0; e < n_ext; e++) sig[ext_slots[e]] = ext_vals[i * n_ext + e];
            for (int m = 0; m < n; m++) x[m] = y[m] + Z[i * n + m];
            evals++;
            if (lc_rhs(F, O, t + h * Cc[i], x, sig, Fv + i * n)) { status = 4; goto done; }
        }
        for (int m = 0; m < 3 * n; m++) if (!isfinite(Fv[m])) { status = 3; goto done; }
        for (int m = 0; m < n; m++) {
            double f0 = Fv[m], f1 = Fv[n + m], f2 = Fv[2 * n + m];
            fr[m] = f0 * TI[0] + f1 * TI[1] + f2 * TI[2] - mr * W[m];
            fc[m] = f0 * (TI[3] + TI[6] * I) + f1 * (TI[4] + TI[7] * I) + f2 * (TI[5] + TI[8] * I)
                    - mc * (W[n + m] + W[2 * n + m] * I);
        }
        lc_solve_real(b, LR, fr, dWr);
        lc_solve_cplx(b, LC, fc, dWc);
        double ss = 0.0;
        for (int m = 0; m < n; m++) {
            dW[m] = dWr[m]; dW[n + m] = creal(dWc[m]); dW[2 * n + m] = cimag(dWc[m]);
            double a0 = dW[m] / scale[m], a1 = dW[n + m] / scale[m], a2 = dW[2 * n + m] / scale[m];
            ss += a0 * a0 + a1 * a1 + a2 * a2;
        }
        double dW_norm = sqrt(ss / (3.0 * n));
        if (!isfinite(dW_norm)) { status = 2; goto done; }
        if (dW_norm_old >= 0.0) {
            rate = dW_norm / dW_norm_old;
            if (rate >= 0.99 || (rate > giveup_rate
                                 && pow(rate, maxiter - k) / (1 - rate) * dW_norm > newton_tol)) {
                status = 1; goto done;
            }
            faccon = rate / (1 - rate);
        }
        for (int m = 0; m < 3 * n; m++) W[m] += dW[m];
        for (int i = 0; i < 3; i++)
            for (int m = 0; m < n; m++)
                Z[i * n + m] = T[3 * i] * W[m] + T[3 * i + 1] * W[n + m] + T[3 * i + 2] * W[2 * n + m];
        if (faccon * dW_norm <= newton_tol) { status = 0; k++; goto done; }
        dW_norm_old = dW_norm;
    }
    k = maxiter;
done:
    free(dWc);
    out[0] = (status == 0 || status == 5) ? k : k + 1;
    out[1] = rate; out[2] = faccon; out[3] = evals;
    return status;
}

/* ---- one step attempt of radau.Radau5.step: the predictor, the Newton iteration
   (lc_newton), the embedded error estimate and, when it passes, the derivative at the
   step's end, in one call.
   dense: NULL (Newton starts from Z0 = 0) or [t_old, h_old, y_old (n), Q (n x 3, row-major)],
   the last step's collocation polynomial y(t) = y_old + Q (x, x^2, x^3), x = (t - t_old)/h_old;
   jump: NULL or n values (after a restart: Z0_i += h C_i jump). EP: E (3) then P (3 x 3).
   ext_vals: 4 rows of n_ext values: the three stages, then the step's end t_new.
   work: 19 n doubles. Outputs: Z, y_new = y + Z_3, err_vec = the error estimate
   (I/(h gamma) - J)^-1 (f + Z^T E / h), ZE = Z^T E / h, Q_new = Z^T P, f_new (only when the
   error norm is <= 1). out: n_iter, rate, faccon, evaluations, error norm, f_new status
   (0 evaluated, -1 not attempted, > 0 an FMI call failed). Returns lc_newton's status. */
int lc_attempt(const Fmus *F, const Ops *O, const Band *b, const Fac *LR, const Fac *LC,
               int n, double t, const double *y, const double *f, double h, double t_new,
               const double *dense, const double *jump, const double *atol, double rtol,
               const double *coef, const double *EP, const int *ext_slots, int n_ext,
               const double *ext_vals, double *sig, double *work, double newton_tol,
               double faccon, int maxiter, double giveup_rate, double *Z, double *y_new,
               double *f_new, double *err_vec, double *ZE, double *Q_new, double *out) {
    const double *Cc = coef, *E = EP, *P = EP + 3;
    double *Z0 = work + 14 * n, *scale = work + 17 * n, *tmp = work + 18 * n;
    if (dense) {
        double t_old = dense[0], h_old = dense[1];
        const double *y_old = dense + 2, *Q = dense + 2 + n;
        for (int i = 0; i < 3; i++) {
            double x = (t + h * Cc[i] - t_old) / h_old, x2 = x * x, x3 = x2 * x;
            for (int m = 0; m < n; m++) {
                double z = y_old[m] + (Q[3 * m] * x + Q[3 * m + 1] * x2 + Q[3 * m + 2] * x3) - y[m];
                Z0[i * n + m] = jump ? z + h * Cc[i] * jump[m] : z;
            }
        }
    } else {
        memset(Z0, 0, sizeof(double) * 3 * (size_t)n);
    }
    for (int m = 0; m < n; m++) scale[m] = atol[m] + fabs(y[m]) * rtol;
    int status = lc_newton(F, O, b, LR, LC, n, t, y, h, Z0, scale, coef, ext_slots, n_ext,
                           ext_vals, sig, work, newton_tol, faccon, maxiter, giveup_rate, Z, out);
    out[4] = NAN; out[5] = -1;
    if (status) return status;
    for (int m = 0; m < n; m++) {
        double z0 = Z[m], z1 = Z[n + m], z2 = Z[2 * n + m];
        y_new[m] = y[m] + z2;
        ZE[m] = (z0 * E[0] + z1 * E[1] + z2 * E[2]) / h;
        tmp[m] = f[m] + ZE[m];
        for (int j = 0; j < 3; j++) Q_new[3 * m + j] = z0 * P[j] + z1 * P[3 + j] + z2 * P[6 + j];
    }
    lc_solve_real(b, LR, tmp, err_vec);
    double ss = 0.0;
    for (int m = 0; m < n; m++) {
        double a = fabs(y[m]), c = fabs(y_new[m]);
        double e = err_vec[m] / (atol[m] + (a > c ? a : c) * rtol);
        ss += e * e;
    }
    double err = n ? sqrt(ss / n) : 0.0;
    out[4] = err;
    if (err <= 1.0) {
        for (int e = 0; e < n_ext; e++) sig[ext_slots[e]] = ext_vals[3 * n_ext + e];
        out[5] = lc_rhs(F, O, t_new, y_new, sig, f_new);
        out[3] += 1;
    }
    return 0;
}
"""

#: The largest border the C factorization takes (:class:`NativeBand`; the layer Plant's
#: border of dense rows is about 130).
NATIVE_MAX_BORDER = 256

_INT = POINTER(c_int)
_DBL = POINTER(c_double)
_VOIDS = POINTER(c_void_p)


class Fmus(ctypes.Structure):
    _fields_ = [("nf", c_int)] + [(k, _VOIDS) for k in ("inst", "setTime", "setX", "getDx",
                                                         "get", "set")] + \
               [("a", _INT), ("n", _INT), ("err", _INT)]


class Ops(ctypes.Structure):
    _fields_ = [("nops", c_int)] + [(k, _INT) for k in ("kind", "fmu", "nvr", "vr_off",
                                                         "slot_off")] + \
               [("vrs", POINTER(c_uint32)), ("slots", _INT), ("term_off", _INT),
                ("term_src", _INT), ("term_coef", _DBL), ("row_const", _DBL), ("buf", _DBL)]


class Band(ctypes.Structure):
    _fields_ = [(k, c_int) for k in ("n", "nI", "nB", "kl", "ku")] + \
               [("pI", _INT), ("pB", _INT)] + \
               [f for part in ("band", "IB", "BI", "BB")
                for f in ((f"n{part}", c_int), (f"{part}_r", _INT), (f"{part}_c", _INT),
                          (f"{part}_v", _DBL))]


class Fac(ctypes.Structure):
    _fields_ = [(k, c_void_p) for k in ("ab", "piv", "X", "BI", "S", "pivS", "work")]


# complex products and quotients as Fortran's (LAPACK's z routines): no C99 NaN/inf recovery
# calls (__muldc3) in the inner loops, Smith's scaled division
CFLAGS = ["-O2", "-fcx-fortran-rules", "-shared", "-fPIC", "-std=c99"]

_LIB: ctypes.CDLL | None | bool = False   # False: not tried yet


def _cache_dir() -> Path:
    root = os.environ.get("LAPCAM_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "lapcam"


def library() -> ctypes.CDLL | None:
    """The compiled shim (compiled once per source version), or None without a C compiler
    or with ``LAPCAM_NO_NATIVE=1`` (the Python paths are used then)."""
    global _LIB
    if _LIB is not False:
        return _LIB
    _LIB = None
    if os.environ.get("LAPCAM_NO_NATIVE"):
        return None
    cc = os.environ.get("CC", "cc")
    digest = hashlib.sha256((SOURCE + " ".join([cc] + CFLAGS)).encode()).hexdigest()[:16]
    folder = _cache_dir() / "cosim_native"
    so = folder / f"cosim_native_{digest}.so"
    try:
        if not so.is_file():
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=folder) as tmp:
                src = Path(tmp) / "cosim_native.c"
                src.write_text(SOURCE)
                out = Path(tmp) / so.name
                proc = subprocess.run([cc, *CFLAGS, str(src), "-o", str(out)],
                                      capture_output=True, text=True)
                if proc.returncode != 0:
                    log.warning("cosim: compiling the C shim failed (%s); using the Python "
                                "paths: %s", cc, proc.stderr[-2000:])
                    return None
                os.replace(out, so)   # atomic: parallel sweep workers may compile at once
        lib = ctypes.CDLL(str(so))
    except (OSError, FileNotFoundError) as exc:
        log.warning("cosim: no C shim (%s); using the Python paths", exc)
        return None
    for name in ("lc_set_states", "lc_run_ops", "lc_get_dx", "lc_rhs"):
        getattr(lib, name).restype = c_int
    lib.lc_set_states.argtypes = [POINTER(Fmus), c_double, c_void_p]
    lib.lc_run_ops.argtypes = [POINTER(Fmus), POINTER(Ops), c_void_p]
    lib.lc_get_dx.argtypes = [POINTER(Fmus), c_void_p]
    lib.lc_rhs.argtypes = [POINTER(Fmus), POINTER(Ops), c_double, c_void_p, c_void_p, c_void_p]
    lib.lc_factor_real.argtypes = [POINTER(Band), POINTER(Fac), c_double]
    lib.lc_factor_real.restype = c_int
    lib.lc_factor_complex_parts.argtypes = [POINTER(Band), POINTER(Fac), c_double, c_double]
    lib.lc_factor_complex_parts.restype = c_int
    lib.lc_attempt.restype = c_int
    lib.lc_attempt.argtypes = [POINTER(Fmus), POINTER(Ops), POINTER(Band), POINTER(Fac),
                               POINTER(Fac), c_int, c_double, c_void_p, c_void_p, c_double,
                               c_double, c_void_p, c_void_p, c_void_p, c_double, c_void_p,
                               c_void_p, c_void_p, c_int, c_void_p, c_void_p, c_void_p,
                               c_double, c_double, c_int, c_double, c_void_p, c_void_p,
                               c_void_p, c_void_p, c_void_p, c_void_p, c_void_p]
    for name in ("lc_solve_real", "lc_solve_cplx"):
        getattr(lib, name).argtypes = [POINTER(Band), POINTER(Fac), c_void_p, c_void_p]
        getattr(lib, name).restype = None
    _LIB = lib
    return lib


def _p(array, ctype=c_int):
    return array.ctypes.data_as(POINTER(ctype))




class NativeFmus:
    """The FMU side of the master's plan for the shim: instances, FMI function pointers,
    state layout; ``ops(list_of__Op)`` packs a batched operation list."""

    WHAT = {1: "fmi3SetTime", 2: "fmi3SetContinuousStates", 3: "fmi3SetFloat64",
            4: "fmi3GetFloat64", 5: "fmi3GetContinuousStateDerivatives"}

    def __init__(self, lib, layout):
        self.lib = lib
        self.fmus = [f for f, _, _ in layout]
        self.index = {id(f): k for k, f in enumerate(self.fmus)}
        nf = len(layout)

        def fptr(fn):
            return ctypes.cast(fn, c_void_p).value

        self._keep = []
        arrays = {}
        for key, fn in (("setTime", "_setTime"), ("setX", "_setX"), ("getDx", "_getDx"),
                        ("get", "_get"), ("set", "_set")):
            arrays[key] = (c_void_p * nf)(*[fptr(getattr(f, fn)) for f in self.fmus])
        arrays["inst"] = (c_void_p * nf)(*[ctypes.cast(f.c, c_void_p).value
                                           for f in self.fmus])
        self.a = np.array([a for _, a, _ in layout], dtype=np.int32)
        self.n = np.array([n for _, _, n in layout], dtype=np.int32)
        self.err = np.zeros(3, dtype=np.int32)
        self._keep += list(arrays.values())
        self.struct = Fmus(nf, *[ctypes.cast(arrays[k], _VOIDS) for k in
                                 ("inst", "setTime", "setX", "getDx", "get", "set")],
                           _p(self.a), _p(self.n), _p(self.err))
        self.ref = ctypes.byref(self.struct)

    def ops(self, ops) -> tuple:
        kind, fmu, nvr, vr_off, slot_off, vrs, slots = [], [], [], [], [], [], []
        term_off, term_src, term_coef, row_const = [0], [], [], []
        for op in ops:
            kind.append(0 if op.kind == "set" else 1)
            fmu.append(self.index[id(op.fmu)])
            nvr.append(op.n)
            vr_off.append(len(vrs))
            slot_off.append(len(slots))
            vrs.extend(op.vrs[:op.n])
            for r, s in enumerate(op.slots):
                slots.append(int(s))
                if op.kind == "set":
                    cols = np.nonzero(op.W[r])[0]
                    term_src.extend(int(c) for c in cols)
                    term_coef.extend(float(op.W[r, c]) for c in cols)
                    row_const.append(float(op.const[r]))
                else:
                    row_const.append(0.0)
                term_off.append(len(term_src))
        arrs = [np.array(v, dtype=np.int32) for v in (kind, fmu, nvr, vr_off, slot_off)]
        vrs_a = np.array(vrs if vrs else [0], dtype=np.uint32)
        slots_a = np.array(slots if slots else [0], dtype=np.int32)
        toff = np.array(term_off, dtype=np.int32)
        tsrc = np.array(term_src if term_src else [0], dtype=np.int32)
        tcoef = np.array(term_coef if term_coef else [0.0])
        rconst = np.array(row_const if row_const else [0.0])
        buf = np.zeros(max([op.n for op in ops], default=1) or 1)
        keep = arrs + [vrs_a, slots_a, toff, tsrc, tcoef, rconst, buf]
        struct = Ops(len(ops), *[_p(a) for a in arrs], _p(vrs_a, c_uint32), _p(slots_a),
                     _p(toff), _p(tsrc), _p(tcoef, c_double), _p(rconst, c_double),
                     _p(buf, c_double))
        return struct, ctypes.byref(struct), keep

    def raise_error(self, status: int, t: float) -> None:
        what, k, s = (int(v) for v in self.err)
        self.fmus[k].check(s, self.WHAT.get(what, "an FMI call"), t)


class NativeBand:
    """C factorization for a :class:`lapcam.pipeline.cosim.linalg.BorderedBanded` structure."""

    def __init__(self, lib, s):
        self.lib, self.s = lib, s
        self.I = np.ascontiguousarray(s.I, dtype=np.int32)
        self.B = np.ascontiguousarray(s.B, dtype=np.int32)
        if len(self.B) > NATIVE_MAX_BORDER:
            raise ValueError(f"border above {NATIVE_MAX_BORDER}")
        parts = []
        self._keep = [self.I, self.B]
        for r, c, v in (s._band, s._IB, s._BI, s._BB):
            r = np.ascontiguousarray(r, dtype=np.int32)
            c = np.ascontiguousarray(c, dtype=np.int32)
            v = np.ascontiguousarray(v, dtype=float)
            self._keep += [r, c, v]
            parts += [len(v), _p(r), _p(c), _p(v, c_double)]
        self.finite = all(np.all(np.isfinite(v)) for _, _, v in
                          (s._band, s._IB, s._BI, s._BB))
        self.struct = Band(s.n, len(self.I), len(self.B), s.kl, s.ku, _p(self.I), _p(self.B),
                           *parts)
        self.ref = ctypes.byref(self.struct)

    def factor_shifted(self, sigma):
        if not (self.finite and np.isfinite(sigma)):
            raise np.linalg.LinAlgError("the Newton matrix has non-finite entries")
        return NativeFactor(self, sigma)


class NativeFactor:
    __slots__ = ("b", "complex", "arrays", "struct", "ref", "_solve", "out")

    def __init__(self, b: NativeBand, sigma):
        s = b.s
        nI, nB, ld = len(b.I), len(b.B), 2 * s.kl + s.ku + 1
        self.b = b
        self.complex = isinstance(sigma, complex)
        # one block of memory for the factors (ab, X, BI, S, work) and one for the pivots
        sizes = (ld * nI, max(nI * nB, 1), max(nB * nI, 1), max(nB * nB, 1), max(s.n, 1))
        data = np.empty(sum(sizes), dtype=complex if self.complex else float)
        piv = np.empty(max(nI, 1) + max(nB, 1), dtype=np.int32)
        self.arrays = (data, piv)
        base, item = data.ctypes.data, data.itemsize
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]) * item + base
        pbase = piv.ctypes.data
        self.struct = Fac(int(offsets[0]), pbase, int(offsets[1]), int(offsets[2]),
                          int(offsets[3]), pbase + 4 * max(nI, 1), int(offsets[4]))
        self.ref = ctypes.byref(self.struct)
        lib = b.lib
        if self.complex:
            info = lib.lc_factor_complex_parts(b.ref, self.ref, sigma.real, sigma.imag)
            self._solve = lib.lc_solve_cplx
        else:
            info = lib.lc_factor_real(b.ref, self.ref, float(sigma))
            self._solve = lib.lc_solve_real
        if info > 0:
            raise np.linalg.LinAlgError(f"banded LU failed (zero pivot in column {info}: a "
                                        f"singular Newton matrix)")
        if info < 0:
            raise np.linalg.LinAlgError(f"the Schur complement of the border is singular "
                                        f"(zero pivot in column {-info})")

    def solve(self, rhs):
        dt = complex if self.complex else float
        rhs = np.ascontiguousarray(rhs, dtype=dt)
        x = np.empty_like(rhs)
        self._solve(self.b.ref, self.ref, rhs.ctypes.data, x.ctypes.data)
        return x
