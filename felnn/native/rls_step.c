/* One step of regularized exponentially weighted RLS, information form, for B
 * learners at once (felnn/optim.py, rls_batched):
 *
 *     R <- lam R + z z' + ridge I,   w <- w - (R^-1 (g / s)) / s
 *
 * with z = f / s the scaled regressor (shared by the batch, or one per learner) and
 * g = -f V_f each learner's own gradient, (B, m). R is stored (m, m, B), arms innermost, so that every
 * line is a loop the compiler vectorizes across learners. There are only IEEE-exact
 * operations here (+ - * / sqrt, no contraction into FMA: -ffp-contract=off), so the
 * vector and scalar forms of a loop agree to the bit: learner b's numbers never depend
 * on another's or on the batch size. A learner whose matrix is not positive definite
 * gets NaN weights (its run then stops); the function returns how many have
 * non-finite weights (-1: out of memory). */
#include <math.h>
#include <stdlib.h>

#define FOR_A _Pragma("GCC ivdep") for (int a = 0; a < nb; ++a)

int felnn_rls_step(int B, int m, int block, double *R, double *w, const double *z, int z_stride, const double *s,
                   int s_stride, const double *g, const double *lam, const double *ridge)
{
    /* z: (m,) shared by the batch (z_stride 0) or (B, m), one regressor per learner; s
     * (the subsystem scales) likewise, or NULL for none. */
    double *L = malloc(sizeof(double) * (size_t)m * m * block);
    double *x = malloc(sizeof(double) * (size_t)m * block);
    double *zb = malloc(sizeof(double) * (size_t)m * block);
    int status = 0;
    if (!L || !x || !zb) { status = -1; goto done; }
    for (int a0 = 0; a0 < B; a0 += block) {
        const int nb = (B - a0 < block) ? B - a0 : block;
        const double *la = lam + a0, *ra = ridge + a0;
        for (int i = 0; i < m; ++i)
            for (int a = 0; a < nb; ++a) zb[(size_t)i * block + a] = z[(size_t)(a0 + a) * z_stride + i];
        for (int i = 0; i < m; ++i) {
            const double *zi = zb + (size_t)i * block;
            for (int k = 0; k < m; ++k) {
                double *rik = R + ((size_t)i * m + k) * B + a0;
                const double *zk = zb + (size_t)k * block;
                FOR_A rik[a] = la[a] * rik[a] + zi[a] * zk[a];
                if (i == k) { FOR_A rik[a] += ra[a]; }
                if (k <= i) {
                    double *lik = L + ((size_t)i * m + k) * block;
                    FOR_A lik[a] = rik[a];
                }
            }
        }
        for (int j = 0; j < m; ++j) {
            double *ljj = L + ((size_t)j * m + j) * block;
            for (int k = 0; k < j; ++k) {
                const double *ljk = L + ((size_t)j * m + k) * block;
                FOR_A ljj[a] -= ljk[a] * ljk[a];
            }
            FOR_A ljj[a] = sqrt(ljj[a]); /* not positive definite: NaN in that lane alone */
            for (int i = j + 1; i < m; ++i) {
                double *lij = L + ((size_t)i * m + j) * block;
                for (int k = 0; k < j; ++k) {
                    const double *lik = L + ((size_t)i * m + k) * block, *ljk = L + ((size_t)j * m + k) * block;
                    FOR_A lij[a] -= lik[a] * ljk[a];
                }
                FOR_A lij[a] /= ljj[a];
            }
        }
        /* R x = g / s: forward then backward substitution. */
        for (int j = 0; j < m; ++j) {
            double *xj = x + (size_t)j * block;
            for (int a = 0; a < nb; ++a)
                xj[a] = g[(size_t)(a0 + a) * m + j] / (s ? s[(size_t)(a0 + a) * s_stride + j] : 1.0);
            for (int k = 0; k < j; ++k) {
                const double *ljk = L + ((size_t)j * m + k) * block, *xk = x + (size_t)k * block;
                FOR_A xj[a] -= ljk[a] * xk[a];
            }
            const double *ljj = L + ((size_t)j * m + j) * block;
            FOR_A xj[a] /= ljj[a];
        }
        for (int j = m - 1; j >= 0; --j) {
            double *xj = x + (size_t)j * block;
            for (int k = j + 1; k < m; ++k) {
                const double *lkj = L + ((size_t)k * m + j) * block, *xk = x + (size_t)k * block;
                FOR_A xj[a] -= lkj[a] * xk[a];
            }
            const double *ljj = L + ((size_t)j * m + j) * block;
            FOR_A xj[a] /= ljj[a];
        }
        for (int k = 0; k < m; ++k) {
            const double *xk = x + (size_t)k * block;
            for (int a = 0; a < nb; ++a)
                w[(size_t)(a0 + a) * m + k] -= xk[a] / (s ? s[(size_t)(a0 + a) * s_stride + k] : 1.0);
        }
        for (int a = 0; a < nb; ++a)
            for (int k = 0; k < m; ++k)
                if (!isfinite(w[(size_t)(a0 + a) * m + k])) { ++status; break; }
    }
done:
    free(L); free(x); free(zb);
    return status;
}
