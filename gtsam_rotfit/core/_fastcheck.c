/* The fast-accept tests of gtsam_rotfit.core.validation.validate_pairs in one
 * compiled pass over the pairs (optional: built when a C compiler is there,
 * else validation runs the same tests in numpy).
 *
 * accept_pairs(r, rp, cov, cov_prime, out, flags, scatter, sym_factor, singular_rtol)
 *   r, rp      (N, 3) float64, C order
 *   cov, cp    (N, 3, 3) float64, C order, or (3, 3) (one matrix for all pairs)
 *   out        (18, N) float64, C order, written: r^T, rp^T, and the sym6
 *              rows (xx, yy, zz, xy, xz, yz) of cov and cov_prime, with the
 *              off-diagonal entries (u / 2) + (l / 2), as covariance_checks.py's
 *   flags      (N,) uint8, written per pair: bit 0 a non-finite point, bit 1
 *              cov not accepted by the fast test, bit 2 cov_prime not, bit 3
 *              their sum not (non-finite, or not regular by the LDL^T test)
 *   scatter    (12,) float64, written: sum r r^T and sum rp rp^T, each as
 *              (xx, yy, zz, xy, xz, yz), for the collinearity screen
 *   returns    the number of pairs with a flag set
 *
 * The arithmetic is that of covariance_checks.py's numpy code operation for
 * operation (IEEE double, no contraction into fused multiply-adds: built with
 * -ffp-contract=off), so that a pair is flagged exactly where the numpy fast
 * tests reject it; the flagged pairs then take the exact numpy tests. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

/* The LDL^T pivots d2, d3 of a symmetric matrix (xx, yy, zz, xy, xz, yz),
 * as linalg.ldl_pivots_into (d1 is xx). */
#define LDL_PIVOTS(xx, yy, zz, xy, xz, yz, d2, d3)   \
    do {                                             \
        double l21_ = (xy) / (xx);                   \
        d2 = (yy) - l21_ * (xy);                     \
        double t_ = (yz) - l21_ * (xz);              \
        double l31_ = ((xz) / (xx)) * (xz);          \
        d3 = (zz) - l31_;                            \
        double l32_ = (t_ / d2) * t_;                \
        d3 = d3 - l32_;                              \
    } while (0)

#define SCATTER_BLOCK 256

static inline double max2(double a, double b) { return a > b ? a : b; }

/* Fast test of one covariance (its nine entries c): its sym6 form into s;
 * returns whether it is accepted: all entries finite, half the asymmetry at
 * most factor * max(max diagonal, tiny), and the three LDL^T pivots
 * positive (covariance_checks._fast_accept). */
static inline int cov_accept(const double *restrict c, double *restrict s, double factor) {
    double xx = c[0], yy = c[4], zz = c[8];
    double a01 = 0.5 * c[1], a10 = 0.5 * c[3];
    double a02 = 0.5 * c[2], a20 = 0.5 * c[6];
    double a12 = 0.5 * c[5], a21 = 0.5 * c[7];
    double xy = a01 + a10, xz = a02 + a20, yz = a12 + a21;
    s[0] = xx;
    s[1] = yy;
    s[2] = zz;
    s[3] = xy;
    s[4] = xz;
    s[5] = yz;
    int finite = isfinite(c[0]) & isfinite(c[1]) & isfinite(c[2]) & isfinite(c[3]) & isfinite(c[4])
                 & isfinite(c[5]) & isfinite(c[6]) & isfinite(c[7]) & isfinite(c[8]);
    /* (max2: the values are finite wherever the result counts) */
    double h = max2(max2(fabs(a01 - a10), fabs(a02 - a20)), fabs(a12 - a21));
    double top = max2(max2(max2(xx, yy), zz), 2.2250738585072014e-308) * factor;
    double d2, d3;
    LDL_PIVOTS(xx, yy, zz, xy, xz, yz, d2, d3);
    return finite & (h <= top) & (d2 > 0.0) & (d3 > 0.0) & (xx > 0.0);
}

/* The pass over pairs lo..hi, for covariance strides cs, ps (9: one matrix
 * per pair, 0: one for all), constants after inlining. */
static inline __attribute__((always_inline)) Py_ssize_t
pass(const double *restrict pr, const double *restrict prp, const double *restrict pc,
     const double *restrict pcp, double *restrict o, uint8_t *restrict f, Py_ssize_t n, Py_ssize_t cs,
     Py_ssize_t ps, double factor, double singular_rtol, double *restrict scatter) {
    Py_ssize_t bad = 0;
    /* the scatters sum x x^T of both sides, summed per block of SCATTER_BLOCK
     * pairs and the blocks then summed (round-off ~(SCATTER_BLOCK + N /
     * SCATTER_BLOCK) eps, not N eps) */
    double total[12] = {0}, part[12] = {0};
    int left = SCATTER_BLOCK;
    for (Py_ssize_t j = 0; j < n; j++) {
        const double *x = pr + 3 * j, *y = prp + 3 * j;
        part[0] += x[0] * x[0];
        part[1] += x[1] * x[1];
        part[2] += x[2] * x[2];
        part[3] += x[0] * x[1];
        part[4] += x[0] * x[2];
        part[5] += x[1] * x[2];
        part[6] += y[0] * y[0];
        part[7] += y[1] * y[1];
        part[8] += y[2] * y[2];
        part[9] += y[0] * y[1];
        part[10] += y[0] * y[2];
        part[11] += y[1] * y[2];
        if (--left == 0 || j + 1 == n) {
            left = SCATTER_BLOCK;
            for (int k = 0; k < 12; k++) {
                total[k] += part[k];
                part[k] = 0.0;
            }
        }
        o[j] = x[0];
        o[n + j] = x[1];
        o[2 * n + j] = x[2];
        o[3 * n + j] = y[0];
        o[4 * n + j] = y[1];
        o[5 * n + j] = y[2];
        int points = isfinite(x[0]) & isfinite(x[1]) & isfinite(x[2]) & isfinite(y[0]) & isfinite(y[1])
                     & isfinite(y[2]);
        double s[6], sp[6];
        int c1 = cov_accept(pc + cs * j, s, factor);
        int c2 = cov_accept(pcp + ps * j, sp, factor);
        for (int k = 0; k < 6; k++) {
            o[(6 + k) * n + j] = s[k];
            o[(12 + k) * n + j] = sp[k];
        }
        /* the sum V0 + V0' and covariance_checks._regular_fast: prod_k d_k / tr > rtol */
        double xx = s[0] + sp[0], yy = s[1] + sp[1], zz = s[2] + sp[2];
        double xy = s[3] + sp[3], xz = s[4] + sp[4], yz = s[5] + sp[5];
        int finite = isfinite(xx) & isfinite(yy) & isfinite(zz) & isfinite(xy) & isfinite(xz) & isfinite(yz);
        double d2, d3;
        LDL_PIVOTS(xx, yy, zz, xy, xz, yz, d2, d3);
        double inv_tr = 1.0 / ((xx + yy) + zz);
        double prod = xx * inv_tr;
        prod = prod * (d2 * inv_tr);
        prod = prod * (d3 * inv_tr);
        int sum_ok = finite & (prod > singular_rtol);
        uint8_t flag = (uint8_t)((!points) | ((!c1) << 1) | ((!c2) << 2) | ((!sum_ok) << 3));
        f[j] = flag;
        bad += flag != 0;
    }
    for (int k = 0; k < 12; k++)
        scatter[k] = total[k];
    return bad;
}

static PyObject *accept_pairs(PyObject *self, PyObject *args) {
    Py_buffer r, rp, cv, cp, out, flags, sc;
    double factor, singular_rtol;
    if (!PyArg_ParseTuple(args, "y*y*y*y*w*w*w*dd", &r, &rp, &cv, &cp, &out, &flags, &sc, &factor,
                          &singular_rtol))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = flags.len;
    Py_ssize_t d = (Py_ssize_t)sizeof(double);
    int c_one = cv.len == 9 * d, p_one = cp.len == 9 * d;
    if (r.len != 3 * n * d || rp.len != 3 * n * d || (!c_one && cv.len != 9 * n * d)
        || (!p_one && cp.len != 9 * n * d) || out.len != 18 * n * d || sc.len != 12 * d) {
        PyErr_Format(PyExc_ValueError,
                     "Expected float64 buffers of 3N, 3N, 9N or 9, 9N or 9, 18N and 12 values for N = %zd flags, "
                     "got %zd, %zd, %zd, %zd, %zd and %zd bytes",
                     n, r.len, rp.len, cv.len, cp.len, out.len, sc.len);
        goto done;
    }
    const double *pr = r.buf, *prp = rp.buf, *pc = cv.buf, *pcp = cp.buf;
    double *o = out.buf;
    uint8_t *f = flags.buf;
    Py_ssize_t bad;
    Py_BEGIN_ALLOW_THREADS
    if (!c_one && !p_one)
        bad = pass(pr, prp, pc, pcp, o, f, n, 9, 9, factor, singular_rtol, (double *)sc.buf);
    else if (c_one && !p_one)
        bad = pass(pr, prp, pc, pcp, o, f, n, 0, 9, factor, singular_rtol, (double *)sc.buf);
    else if (!c_one && p_one)
        bad = pass(pr, prp, pc, pcp, o, f, n, 9, 0, factor, singular_rtol, (double *)sc.buf);
    else
        bad = pass(pr, prp, pc, pcp, o, f, n, 0, 0, factor, singular_rtol, (double *)sc.buf);
    Py_END_ALLOW_THREADS
    result = PyLong_FromSsize_t(bad);
done:
    PyBuffer_Release(&r);
    PyBuffer_Release(&rp);
    PyBuffer_Release(&cv);
    PyBuffer_Release(&cp);
    PyBuffer_Release(&out);
    PyBuffer_Release(&flags);
    PyBuffer_Release(&sc);
    return result;
}

static PyMethodDef methods[] = {
    {"accept_pairs", accept_pairs, METH_VARARGS,
     "accept_pairs(r, rp, cov, cov_prime, out, flags, scatter, sym_factor, singular_rtol) -> number of flagged pairs"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fastcheck",
                                    "validate_pairs' fast-accept tests in one compiled pass", -1, methods};

PyMODINIT_FUNC PyInit__fastcheck(void) { return PyModule_Create(&module); }
