/* The normal equations of the compressed set factors (factors._guard.compress)
 * in one compiled pass over the pairs (optional: built when a C compiler is
 * there, else the same sums come from the numpy blocks of factors.whitening).
 *
 * normal_sums(r, rp, V, Vp, R, t, sqrt_w, pose, jacobian, H, g, pivot_rtol)
 *   r, rp      (3, N) float64, C order: the pairs (PairData.r, .rp)
 *   V, Vp      (6, N) float64, C order: their covariances, sym6 rows
 *              (xx, yy, zz, xy, xz, yz)
 *   R          (3, 3) float64, C order; t (3,) float64 (ignored unless pose)
 *   sqrt_w     (N,) float64 pair weights' square roots, or an empty buffer
 *   pose       1: residual e = r' - R r - t on a Pose3, tangent (omega, v);
 *              0: e = r' - R r on a Rot3, tangent omega
 *   jacobian   1: also H = J^T J and g = J^T z (P = 6 or 3)
 *   H, g       (P, P) and (P,) float64, written when jacobian
 *   returns    (|z|^2, index): index -1, or the first pair whose
 *              Sigma = V0' + R V0 R^T fails whitening.cholesky_inverse's
 *              pivot test (nothing else is meaningful then)
 *
 * Per pair, as factors.whitening.whiten on the models' terms (pose.py's
 * PosePairsModel.whitened, rotation.py's RotationPairsModel.whitened):
 * z = M e with M = L^-1, Sigma = L L^T; dz/domega_k = M (s x R_k) -
 * Phi(M S_k M^T) z with S_k = [R_k]x U - U [R_k]x, U = R V0 R^T, s = R r,
 * R_k the k-th column of R, Phi the lower triangle with half its diagonal;
 * dz/dv_k = -M R_k. Both are 3x3 matrices times R (dz/domega = A R,
 * dz/dv = -M R, see the loop), so the pairs' sums of A^T A, A^T M, M^T M,
 * A^T z and M^T z give J^T J and J^T z with R applied once at the end. The
 * sums are accumulated per block of SUM_BLOCK pairs and the blocks then
 * summed (round-off ~(SUM_BLOCK + N / SUM_BLOCK) eps). Equal to the numpy
 * blocks' sums to round-off, not bit for bit (another order of operations). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define SUM_BLOCK 256

static PyObject *normal_sums(PyObject *self, PyObject *args) {
    Py_buffer r, rp, V, Vp, Rb, tb, wb, Hb, gb;
    int pose, jacobian;
    double pivot_rtol;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*ppw*w*d", &r, &rp, &V, &Vp, &Rb, &tb, &wb, &pose, &jacobian, &Hb,
                          &gb, &pivot_rtol))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t d = (Py_ssize_t)sizeof(double);
    const Py_ssize_t n = r.len / (3 * d);
    const int P = pose ? 6 : 3;
    if (r.len != 3 * n * d || rp.len != 3 * n * d || V.len != 6 * n * d || Vp.len != 6 * n * d || Rb.len != 9 * d
        || tb.len != 3 * d || (wb.len != 0 && wb.len != n * d) || Hb.len != P * P * d || gb.len != P * d) {
        PyErr_Format(PyExc_ValueError,
                     "Expected float64 buffers of 3N, 3N, 6N, 6N, 9, 3, N or 0, P*P and P values (N = %zd, P = %d), "
                     "got %zd, %zd, %zd, %zd, %zd, %zd, %zd, %zd and %zd bytes",
                     n, P, r.len, rp.len, V.len, Vp.len, Rb.len, tb.len, wb.len, Hb.len, gb.len);
        goto done;
    }
    const double *pr = r.buf, *prp = rp.buf, *pV = V.buf, *pVp = Vp.buf, *pw = wb.len ? wb.buf : NULL;
    const double *Rm = Rb.buf, *tv = tb.buf;
    double R[3][3], t[3];
    for (int i = 0; i < 3; i++) {
        t[i] = pose ? tv[i] : 0.0;
        for (int k = 0; k < 3; k++)
            R[i][k] = Rm[3 * i + k];
    }
    /* the per-pair sums, per block of SUM_BLOCK pairs (then into the totals):
     * sum A^T A, A^T M, M^T M (weighted), A^T z, M^T z and |z|^2 */
    double SAA[3][3] = {{0}}, SAM[3][3] = {{0}}, SMM[3][3] = {{0}}, gA[3] = {0}, gM[3] = {0};
    double TAA[3][3] = {{0}}, TAM[3][3] = {{0}}, TMM[3][3] = {{0}}, tA[3] = {0}, tM[3] = {0};
    double zztot = 0.0, zzpart = 0.0;
    Py_ssize_t bad = -1;
    int left = SUM_BLOCK;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t j = 0; j < n; j++) {
        double x[3] = {pr[j], pr[n + j], pr[2 * n + j]};
        double v[3][3], S[3][3], s[3], e[3], U[3][3], RV[3][3];
        /* V0 as a full matrix */
        v[0][0] = pV[j];
        v[1][1] = pV[n + j];
        v[2][2] = pV[2 * n + j];
        v[0][1] = v[1][0] = pV[3 * n + j];
        v[0][2] = v[2][0] = pV[4 * n + j];
        v[1][2] = v[2][1] = pV[5 * n + j];
        for (int i = 0; i < 3; i++) {
            s[i] = R[i][0] * x[0] + R[i][1] * x[1] + R[i][2] * x[2];
            for (int k = 0; k < 3; k++)
                RV[i][k] = R[i][0] * v[0][k] + R[i][1] * v[1][k] + R[i][2] * v[2][k];
        }
        for (int i = 0; i < 3; i++)
            for (int k = 0; k < 3; k++)
                U[i][k] = RV[i][0] * R[k][0] + RV[i][1] * R[k][1] + RV[i][2] * R[k][2];
        /* U symmetric (its two triangles agree to round-off: take the mean) */
        for (int i = 0; i < 3; i++)
            for (int k = 0; k < i; k++)
                U[i][k] = U[k][i] = 0.5 * (U[i][k] + U[k][i]);
        S[0][0] = pVp[j] + U[0][0];
        S[1][1] = pVp[n + j] + U[1][1];
        S[2][2] = pVp[2 * n + j] + U[2][2];
        S[0][1] = pVp[3 * n + j] + U[0][1];
        S[0][2] = pVp[4 * n + j] + U[0][2];
        S[1][2] = pVp[5 * n + j] + U[1][2];
        for (int i = 0; i < 3; i++)
            e[i] = prp[i * n + j] - s[i] - t[i];
        /* Cholesky and its inverse M (whitening.cholesky_inverse) */
        double scale = (S[0][0] + S[1][1] + S[2][2]) * pivot_rtol / 3.0;
        double l00 = sqrt(S[0][0]);
        double l10 = S[0][1] / l00, l20 = S[0][2] / l00;
        double p1 = S[1][1] - l10 * l10;
        double l11 = sqrt(p1);
        double l21 = (S[1][2] - l20 * l10) / l11;
        double p2 = S[2][2] - l20 * l20 - l21 * l21;
        double l22 = sqrt(p2);
        if (!(S[0][0] > scale && p1 > scale && p2 > scale)) {
            bad = j;
            break;
        }
        double m00 = 1.0 / l00, m11 = 1.0 / l11, m22 = 1.0 / l22;
        double m10 = -l10 * m00 * m11, m21 = -l21 * m11 * m22;
        double m20 = -(m21 * l10 + m22 * l20) * m00;
        double M[3][3] = {{m00, 0.0, 0.0}, {m10, m11, 0.0}, {m20, m21, m22}};
        double sw = pw ? pw[j] : 1.0;
        double z[3] = {m00 * e[0], m10 * e[0] + m11 * e[1], m20 * e[0] + m21 * e[1] + m22 * e[2]};
        double zw[3] = {sw * z[0], sw * z[1], sw * z[2]};
        zzpart += zw[0] * zw[0] + zw[1] * zw[1] + zw[2] * zw[2];
        if (jacobian) {
            /* Phi(M S_k M^T) z = Q R_k, row i of Q: q_i = (U m_i) x v_i - m_i x (U v_i),
             * m_i row i of M, v_i = sum_{l<i} z_l m_l + z_i m_i / 2 (S_k = [R_k]x U -
             * U [R_k]x: v^T S_k m = R_k . ((U m) x v - m x (U v))); M (s x R_k) =
             * M [s]x R_k: dz/domega = A R with A = M [s]x - Q, dz/dv = -M R */
            double A[3][3];
            for (int i = 0; i < 3; i++) {
                double vi[3], Um[3], Uv[3];
                for (int m = 0; m < 3; m++) {
                    double acc = 0.5 * z[i] * M[i][m];
                    for (int l = 0; l < i; l++)
                        acc += z[l] * M[l][m];
                    vi[m] = acc;
                }
                for (int m = 0; m < 3; m++) {
                    Um[m] = U[m][0] * M[i][0] + U[m][1] * M[i][1] + U[m][2] * M[i][2];
                    Uv[m] = U[m][0] * vi[0] + U[m][1] * vi[1] + U[m][2] * vi[2];
                }
                const double *mi = M[i];
                double q[3] = {(Um[1] * vi[2] - Um[2] * vi[1]) - (mi[1] * Uv[2] - mi[2] * Uv[1]),
                               (Um[2] * vi[0] - Um[0] * vi[2]) - (mi[2] * Uv[0] - mi[0] * Uv[2]),
                               (Um[0] * vi[1] - Um[1] * vi[0]) - (mi[0] * Uv[1] - mi[1] * Uv[0])};
                /* row i of M [s]x: m_i^T [s]x = (m_i x s)^T */
                double ms[3] = {mi[1] * s[2] - mi[2] * s[1], mi[2] * s[0] - mi[0] * s[2], mi[0] * s[1] - mi[1] * s[0]};
                for (int m = 0; m < 3; m++)
                    A[i][m] = sw * (ms[m] - q[m]);
            }
            double Mw[3][3];
            for (int i = 0; i < 3; i++)
                for (int m = 0; m < 3; m++)
                    Mw[i][m] = sw * M[i][m];
            for (int a = 0; a < 3; a++) {
                gA[a] += A[0][a] * zw[0] + A[1][a] * zw[1] + A[2][a] * zw[2];
                for (int b = a; b < 3; b++)
                    SAA[a][b] += A[0][a] * A[0][b] + A[1][a] * A[1][b] + A[2][a] * A[2][b];
            }
            if (pose) {
                for (int a = 0; a < 3; a++) {
                    gM[a] += Mw[0][a] * zw[0] + Mw[1][a] * zw[1] + Mw[2][a] * zw[2];
                    for (int b = 0; b < 3; b++)
                        SAM[a][b] += A[0][a] * Mw[0][b] + A[1][a] * Mw[1][b] + A[2][a] * Mw[2][b];
                    for (int b = a; b < 3; b++)
                        SMM[a][b] += Mw[0][a] * Mw[0][b] + Mw[1][a] * Mw[1][b] + Mw[2][a] * Mw[2][b];
                }
            }
        }
        if (--left == 0 || j + 1 == n) {
            left = SUM_BLOCK;
            zztot += zzpart;
            zzpart = 0.0;
            for (int a = 0; a < 3; a++) {
                tA[a] += gA[a];
                tM[a] += gM[a];
                gA[a] = gM[a] = 0.0;
                for (int b = 0; b < 3; b++) {
                    TAA[a][b] += SAA[a][b];
                    TAM[a][b] += SAM[a][b];
                    TMM[a][b] += SMM[a][b];
                    SAA[a][b] = SAM[a][b] = SMM[a][b] = 0.0;
                }
            }
        }
    }
    Py_END_ALLOW_THREADS
    if (jacobian && bad < 0) {
        /* H = [[R^T TAA R, -R^T TAM R], [., R^T TMM R]], g = [R^T tA, -R^T tM] */
        for (int a = 0; a < 3; a++)
            for (int b = 0; b < a; b++) {
                TAA[a][b] = TAA[b][a];
                TMM[a][b] = TMM[b][a];
            }
        double *H = Hb.buf, *g = gb.buf;
        double T[3][3][3];
        const double (*blk[3])[3] = {TAA, TAM, TMM};
        for (int w = 0; w < (pose ? 3 : 1); w++) /* T[w] = R^T blk[w] R */
            for (int a = 0; a < 3; a++)
                for (int b = 0; b < 3; b++) {
                    double acc = 0.0;
                    for (int k = 0; k < 3; k++)
                        for (int l = 0; l < 3; l++)
                            acc += R[k][a] * blk[w][k][l] * R[l][b];
                    T[w][a][b] = acc;
                }
        for (int a = 0; a < 3; a++) {
            g[a] = R[0][a] * tA[0] + R[1][a] * tA[1] + R[2][a] * tA[2];
            if (pose)
                g[3 + a] = -(R[0][a] * tM[0] + R[1][a] * tM[1] + R[2][a] * tM[2]);
            for (int b = 0; b < 3; b++) {
                H[a * P + b] = 0.5 * (T[0][a][b] + T[0][b][a]);
                if (pose) {
                    H[a * P + 3 + b] = H[(3 + b) * P + a] = -T[1][a][b];
                    H[(3 + a) * P + 3 + b] = 0.5 * (T[2][a][b] + T[2][b][a]);
                }
            }
        }
    }
    result = Py_BuildValue("(dn)", zztot, bad);
done:
    PyBuffer_Release(&r);
    PyBuffer_Release(&rp);
    PyBuffer_Release(&V);
    PyBuffer_Release(&Vp);
    PyBuffer_Release(&Rb);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&wb);
    PyBuffer_Release(&Hb);
    PyBuffer_Release(&gb);
    return result;
}

static PyMethodDef methods[] = {
    {"normal_sums", normal_sums, METH_VARARGS,
     "normal_sums(r, rp, V, Vp, R, t, sqrt_w, pose, jacobian, H, g, pivot_rtol) -> (|z|^2, bad index or -1)"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fastnormal",
                                    "the compressed set factors' normal equations in one compiled pass", -1,
                                    methods};

PyMODINIT_FUNC PyInit__fastnormal(void) { return PyModule_Create(&module); }
