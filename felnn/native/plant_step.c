/* The batched plant's control period: B arms in lockstep, each through nsub physics
 * steps of  (A + M(q)) qdd = C V - h(q, qd) - B qd - Fc tanh(qd / w)  (all in one
 * linear-in-parameters form, see felnn/plant/batched.py) and semi-implicit Euler,
 * qd += dt qdd, q += dt qd: PyBullet's integration of the same equation.
 *
 * The dynamics come as tables: trig atoms cos/sin of sums of joint angles, rate atoms
 * (sums of joint velocities), tanh atoms, and monomials built as a tree (monomial k =
 * monomial parent[k] * atom atom[k]). Torque-space bias terms (row, monomial) and mass
 * terms (row, column, monomial) carry one coefficient per arm. Arms are processed in
 * blocks of BLOCK lanes with the arm index innermost, so every line below is a loop the
 * compiler vectorizes across arms. The trip count is the constant BLOCK and a short
 * last block is padded with copies of its last arm, so every arm goes through the same
 * vector code (vector and scalar sin/cos/tanh differ in the last bit): an arm's
 * numbers never depend on the other arms' or on the batch size. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* glibc's vector math (libmvec) has SIMD forms of these; declared here so that the arm
 * loops call them without -ffast-math (which would also drop NaN semantics). */
#if defined(FELNN_LIBMVEC)
#pragma omp declare simd notinbranch
double sin(double);
#pragma omp declare simd notinbranch
double cos(double);
#pragma omp declare simd notinbranch
double tanh(double);
#endif

/* The arm loops touch disjoint rows of the work buffers: ivdep lets them vectorize. */
#define BLOCK 32
#define FOR_A _Pragma("GCC ivdep") for (int a = 0; a < BLOCK; ++a)

int felnn_plant_period(
    int B, int n, int nsub, double dt, double inv_width,
    int T, const int *ang_ptr, const int *ang_idx,
    int R, const int *rate_ptr, const int *rate_idx,
    int P, const int *parent, const int *atom,
    int NB, const int *bias_row, const int *bias_mono,
    int NM, const int *mass_row, const int *mass_col, const int *mass_mono,
    const double *coef,   /* (NB + NM, B): bias coefficients, then mass coefficients */
    const double *cv,     /* (B, n): gain * saturated voltage, N m */
    double *q, double *qd /* (B, n), in and out */)
{
    /* Returns the number of arms whose state is not finite after the period (-1: out of
     * memory); their rows hold NaN, the others are exact. */
    /* Atom layout: 0 = one, 1..T cos, T+1..2T sin, rates, n qdd atoms (= 1: the mass
     * terms carry their column), n tanh atoms. */
    const int n_atoms = 1 + 2 * T + R + 2 * n;
    const int nbmax = BLOCK;
    const int NT = NB + NM;
    double *atoms = malloc(sizeof(double) * (size_t)n_atoms * nbmax);
    double *mono = malloc(sizeof(double) * (size_t)P * nbmax);
    double *x = malloc(sizeof(double) * (size_t)n * nbmax);
    double *v = malloc(sizeof(double) * (size_t)n * nbmax);
    double *u = malloc(sizeof(double) * (size_t)n * nbmax);
    double *r = malloc(sizeof(double) * (size_t)n * nbmax);
    double *m = malloc(sizeof(double) * (size_t)n * n * nbmax);
    double *cb = malloc(sizeof(double) * (size_t)(NT > 0 ? NT : 1) * nbmax);
    int status = 0;
    if (!atoms || !mono || !x || !v || !u || !r || !m || !cb) { status = -1; goto done; }
    for (int a = 0; a < nbmax; ++a) atoms[a] = 1.0;
    for (int k = 0; k < n; ++k)
        for (int a = 0; a < nbmax; ++a) atoms[(size_t)(1 + 2 * T + R + k) * nbmax + a] = 1.0;
    for (int a = 0; a < nbmax; ++a) mono[a] = 1.0;

    for (int a0 = 0; a0 < B; a0 += nbmax) {
        const int nb = (B - a0 < BLOCK) ? B - a0 : BLOCK;
        /* Lanes past the batch's end repeat its last arm: valid numbers, results dropped. */
        for (int j = 0; j < n; ++j) {
            double *xj = x + (size_t)j * nbmax, *vj = v + (size_t)j * nbmax, *uj = u + (size_t)j * nbmax;
            for (int a = 0; a < BLOCK; ++a) {
                const size_t src = (size_t)(a0 + (a < nb ? a : nb - 1)) * n + j;
                xj[a] = q[src]; vj[a] = qd[src]; uj[a] = cv[src];
            }
        }
        for (int t = 0; t < NT; ++t) {
            double *ct = cb + (size_t)t * nbmax;
            const double *src = coef + (size_t)t * B + a0;
            for (int a = 0; a < BLOCK; ++a) ct[a] = src[a < nb ? a : nb - 1];
        }
        for (int s = 0; s < nsub; ++s) {
            for (int i = 0; i < T; ++i) {
                double *c = atoms + (size_t)(1 + i) * nbmax, *sn = atoms + (size_t)(1 + T + i) * nbmax;
                FOR_A c[a] = 0.0;
                for (int g = ang_ptr[i]; g < ang_ptr[i + 1]; ++g) {
                    const double *xg = x + (size_t)ang_idx[g] * nbmax;
                    FOR_A c[a] += xg[a];
                }
                FOR_A sn[a] = sin(c[a]);
                FOR_A c[a] = cos(c[a]);
            }
            for (int i = 0; i < R; ++i) {
                double *ra = atoms + (size_t)(1 + 2 * T + i) * nbmax;
                FOR_A ra[a] = 0.0;
                for (int g = rate_ptr[i]; g < rate_ptr[i + 1]; ++g) {
                    const double *vg = v + (size_t)rate_idx[g] * nbmax;
                    FOR_A ra[a] += vg[a];
                }
            }
            for (int j = 0; j < n; ++j) {
                double *sg = atoms + (size_t)(1 + 2 * T + R + n + j) * nbmax;
                const double *vj = v + (size_t)j * nbmax;
                FOR_A sg[a] = tanh(vj[a] * inv_width);
            }
            for (int k = 1; k < P; ++k) {
                double *mk = mono + (size_t)k * nbmax;
                const double *mp = mono + (size_t)parent[k] * nbmax, *at = atoms + (size_t)atom[k] * nbmax;
                FOR_A mk[a] = mp[a] * at[a];
            }
            for (int j = 0; j < n; ++j) {
                double *rj = r + (size_t)j * nbmax;
                const double *uj = u + (size_t)j * nbmax;
                FOR_A rj[a] = uj[a];
            }
            memset(m, 0, sizeof(double) * (size_t)n * n * nbmax);
            for (int t = 0; t < NB; ++t) {
                double *rj = r + (size_t)bias_row[t] * nbmax;
                const double *mk = mono + (size_t)bias_mono[t] * nbmax, *ct = cb + (size_t)t * nbmax;
                FOR_A rj[a] -= ct[a] * mk[a];
            }
            for (int t = 0; t < NM; ++t) {
                double *mjk = m + ((size_t)mass_row[t] * n + mass_col[t]) * nbmax;
                const double *mk = mono + (size_t)mass_mono[t] * nbmax, *ct = cb + (size_t)(NB + t) * nbmax;
                FOR_A mjk[a] += ct[a] * mk[a];
            }
            /* Cholesky of the lower triangle, in place, then the two triangular solves. */
            for (int j = 0; j < n; ++j) {
                double *mjj = m + ((size_t)j * n + j) * nbmax;
                for (int k = 0; k < j; ++k) {
                    const double *ljk = m + ((size_t)j * n + k) * nbmax;
                    FOR_A mjj[a] -= ljk[a] * ljk[a];
                }
                /* Not positive definite (a non-finite state): sqrt gives NaN in that lane
                 * alone, which its arm carries on; the other arms are untouched. */
                FOR_A mjj[a] = sqrt(mjj[a]);
                for (int i = j + 1; i < n; ++i) {
                    double *mij = m + ((size_t)i * n + j) * nbmax;
                    for (int k = 0; k < j; ++k) {
                        const double *lik = m + ((size_t)i * n + k) * nbmax, *ljk = m + ((size_t)j * n + k) * nbmax;
                        FOR_A mij[a] -= lik[a] * ljk[a];
                    }
                    FOR_A mij[a] /= mjj[a];
                }
            }
            for (int j = 0; j < n; ++j) {
                double *rj = r + (size_t)j * nbmax;
                for (int k = 0; k < j; ++k) {
                    const double *ljk = m + ((size_t)j * n + k) * nbmax, *rk = r + (size_t)k * nbmax;
                    FOR_A rj[a] -= ljk[a] * rk[a];
                }
                const double *ljj = m + ((size_t)j * n + j) * nbmax;
                FOR_A rj[a] /= ljj[a];
            }
            for (int j = n - 1; j >= 0; --j) {
                double *rj = r + (size_t)j * nbmax;
                for (int k = j + 1; k < n; ++k) {
                    const double *lkj = m + ((size_t)k * n + j) * nbmax, *rk = r + (size_t)k * nbmax;
                    FOR_A rj[a] -= lkj[a] * rk[a];
                }
                const double *ljj = m + ((size_t)j * n + j) * nbmax;
                FOR_A rj[a] /= ljj[a];
            }
            for (int j = 0; j < n; ++j) {
                double *xj = x + (size_t)j * nbmax, *vj = v + (size_t)j * nbmax;
                const double *rj = r + (size_t)j * nbmax;
                FOR_A { vj[a] += dt * rj[a]; xj[a] += dt * vj[a]; }
            }
        }
        for (int j = 0; j < n; ++j) {
            const double *xj = x + (size_t)j * nbmax, *vj = v + (size_t)j * nbmax;
            for (int a = 0; a < nb; ++a) { q[(size_t)(a0 + a) * n + j] = xj[a]; qd[(size_t)(a0 + a) * n + j] = vj[a]; }
        }
        for (int a = 0; a < nb; ++a)
            for (int j = 0; j < n; ++j)
                if (!isfinite(q[(size_t)(a0 + a) * n + j]) || !isfinite(qd[(size_t)(a0 + a) * n + j])) { ++status; break; }
    }
done:
    free(atoms); free(mono); free(x); free(v); free(u); free(r); free(m); free(cb);
    return status;
}
