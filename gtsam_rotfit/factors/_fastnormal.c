/* The normal equations of the compressed set factors (factors._guard.compress)
 * in one compiled pass over the pairs, and those of the compressed track factor
 * (factors.track, track_sums below) in one pass over the landmarks, and those
 * of the compressed between factor (factors.pose, between_sums below) in one
 * pass over the pairs (optional:
 * built when a C compiler is there, else the same sums come from the numpy
 * blocks of factors.whitening and factors.track).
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
#include <stdint.h>

#define SUM_BLOCK 256

static void sym_from6(const double *p, Py_ssize_t n, Py_ssize_t j, double v[3][3]) {
    v[0][0] = p[j];
    v[1][1] = p[n + j];
    v[2][2] = p[2 * n + j];
    v[0][1] = v[1][0] = p[3 * n + j];
    v[0][2] = v[2][0] = p[4 * n + j];
    v[1][2] = v[2][1] = p[5 * n + j];
}

/* U = R V R^T (its two triangles averaged) */
static void congruence(double R[3][3], double v[3][3], double U[3][3]) {
    double RV[3][3];
    for (int i = 0; i < 3; i++)
        for (int k = 0; k < 3; k++)
            RV[i][k] = R[i][0] * v[0][k] + R[i][1] * v[1][k] + R[i][2] * v[2][k];
    for (int i = 0; i < 3; i++)
        for (int k = 0; k < 3; k++)
            U[i][k] = RV[i][0] * R[k][0] + RV[i][1] * R[k][1] + RV[i][2] * R[k][2];
    for (int i = 0; i < 3; i++)
        for (int k = 0; k < i; k++)
            U[i][k] = U[k][i] = 0.5 * (U[i][k] + U[k][i]);
}

/* Q with Phi(M S_k M^T) z = Q R_k for S_k = [R_k]x U - U [R_k]x: row i of Q
 * is q_i = (U m_i) x v_i - m_i x (U v_i), m_i row i of M, v_i = sum_{l<i}
 * z_l m_l + z_i m_i / 2 (v^T S_k m = R_k . ((U m) x v - m x (U v))) */
static void phi_rows(double M[3][3], const double z[3], double U[3][3], double Q[3][3]) {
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
        Q[i][0] = (Um[1] * vi[2] - Um[2] * vi[1]) - (mi[1] * Uv[2] - mi[2] * Uv[1]);
        Q[i][1] = (Um[2] * vi[0] - Um[0] * vi[2]) - (mi[2] * Uv[0] - mi[0] * Uv[2]);
        Q[i][2] = (Um[0] * vi[1] - Um[1] * vi[0]) - (mi[0] * Uv[1] - mi[1] * Uv[0]);
    }
}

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
        double v[3][3], S[3][3], s[3], e[3], U[3][3];
        sym_from6(pV, n, j, v); /* V0 as a full matrix */
        congruence(R, v, U);
        for (int i = 0; i < 3; i++)
            s[i] = R[i][0] * x[0] + R[i][1] * x[1] + R[i][2] * x[2];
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
            /* Phi(M S_k M^T) z = Q R_k (phi_rows); M (s x R_k) = M [s]x R_k:
             * dz/domega = A R with A = M [s]x - Q, dz/dv = -M R */
            double A[3][3], Q[3][3];
            phi_rows(M, z, U, Q);
            for (int i = 0; i < 3; i++) {
                const double *mi = M[i];
                /* row i of M [s]x: m_i^T [s]x = (m_i x s)^T */
                double ms[3] = {mi[1] * s[2] - mi[2] * s[1], mi[2] * s[0] - mi[0] * s[2], mi[0] * s[1] - mi[1] * s[0]};
                for (int m = 0; m < 3; m++)
                    A[i][m] = sw * (ms[m] - Q[i][m]);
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


/* between_sums(ri, rj, Vi, Vj, Ri, ti, Rj, tj, sqrt_w, jacobian, H, g, pivot_rtol)
 *   ri, rj     (3, N) float64, C order: the landmarks in frames i and j
 *              (PairData.r, .rp of PointSetBetweenFactor)
 *   Vi, Vj     (6, N) float64, C order: their covariances, sym6 rows
 *   Ri, ti, Rj, tj   (3, 3), (3,), (3, 3), (3,) float64: the two poses
 *   sqrt_w     (N,) float64 pair weights' square roots, or an empty buffer
 *   jacobian   1: also H = J^T J (12, 12) and g = J^T z (12,), tangent
 *              (omega_i, v_i, omega_j, v_j)
 *   returns    (|z|^2, index): index -1, or the first pair whose
 *              Sigma = Ri Vi Ri^T + Rj Vj Rj^T fails the pivot test of
 *              normal_sums (nothing else is meaningful then)
 *
 * Per pair, the terms of pose.py's BetweenPairsModel.whitened through
 * whitening.whiten: e = (s_i + t_i) - (s_j + t_j), s = R r, z = M e with
 * M = L^-1, Sigma = U_i + U_j = L L^T, U = R V R^T. With Q(U) the 3x3
 * matrix of phi_rows (Phi(M S_k M^T) z = Q(U) R_k for S_k = [R_k]x U -
 * U [R_k]x; here M, z of the summed Sigma, U of one side):
 * dz/domega_i = A_i R_i, A_i = -M [s_i]x - Q(U_i); dz/dv_i = M R_i;
 * dz/domega_j = A_j R_j, A_j = M [s_j]x - Q(U_j); dz/dv_j = -M R_j. So
 * J = [A_i | M | A_j | -M] blockdiag(R_i, R_i, R_j, R_j): the pairs' sums
 * of B^T B and B^T z for B = [A_i | M | A_j] (3 x 9) give J^T J and J^T z
 * with the rotations applied once at the end. Blocked summation and
 * round-off as normal_sums. */
static PyObject *between_sums(PyObject *self, PyObject *args) {
    Py_buffer ri, rj, Vi, Vj, Rib, tib, Rjb, tjb, wb, Hb, gb;
    int jacobian;
    double pivot_rtol;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*pw*w*d", &ri, &rj, &Vi, &Vj, &Rib, &tib, &Rjb, &tjb, &wb,
                          &jacobian, &Hb, &gb, &pivot_rtol))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t d = (Py_ssize_t)sizeof(double);
    const Py_ssize_t n = ri.len / (3 * d);
    if (ri.len != 3 * n * d || rj.len != 3 * n * d || Vi.len != 6 * n * d || Vj.len != 6 * n * d
        || Rib.len != 9 * d || tib.len != 3 * d || Rjb.len != 9 * d || tjb.len != 3 * d
        || (wb.len != 0 && wb.len != n * d) || Hb.len != 144 * d || gb.len != 12 * d) {
        PyErr_Format(PyExc_ValueError,
                     "Expected float64 buffers of 3N, 3N, 6N, 6N, 9, 3, 9, 3, N or 0, 144 and 12 values (N = %zd), "
                     "got %zd, %zd, %zd, %zd, %zd, %zd, %zd, %zd, %zd, %zd and %zd bytes",
                     n, ri.len, rj.len, Vi.len, Vj.len, Rib.len, tib.len, Rjb.len, tjb.len, wb.len, Hb.len, gb.len);
        goto done;
    }
    const double *pri = ri.buf, *prj = rj.buf, *pVi = Vi.buf, *pVj = Vj.buf, *pw = wb.len ? wb.buf : NULL;
    double Ri[3][3], Rj[3][3], ti[3], tj[3];
    for (int a = 0; a < 3; a++) {
        ti[a] = ((const double *)tib.buf)[a];
        tj[a] = ((const double *)tjb.buf)[a];
        for (int k = 0; k < 3; k++) {
            Ri[a][k] = ((const double *)Rib.buf)[3 * a + k];
            Rj[a][k] = ((const double *)Rjb.buf)[3 * a + k];
        }
    }
    /* sums of B^T B (upper triangle) and B^T z, per block of SUM_BLOCK pairs, then into the totals */
    double SBB[9][9] = {{0}}, gB[9] = {0}, TBB[9][9] = {{0}}, tB[9] = {0};
    double zztot = 0.0, zzpart = 0.0;
    Py_ssize_t bad = -1;
    int left = SUM_BLOCK;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t j = 0; j < n; j++) {
        double xi[3] = {pri[j], pri[n + j], pri[2 * n + j]}, xj[3] = {prj[j], prj[n + j], prj[2 * n + j]};
        double v[3][3], Ui[3][3], Uj[3][3], si[3], sj[3], e[3];
        sym_from6(pVi, n, j, v);
        congruence(Ri, v, Ui);
        sym_from6(pVj, n, j, v);
        congruence(Rj, v, Uj);
        for (int a = 0; a < 3; a++) {
            si[a] = Ri[a][0] * xi[0] + Ri[a][1] * xi[1] + Ri[a][2] * xi[2];
            sj[a] = Rj[a][0] * xj[0] + Rj[a][1] * xj[1] + Rj[a][2] * xj[2];
        }
        for (int a = 0; a < 3; a++)
            e[a] = (si[a] + ti[a]) - (sj[a] + tj[a]);
        double S00 = Ui[0][0] + Uj[0][0], S11 = Ui[1][1] + Uj[1][1], S22 = Ui[2][2] + Uj[2][2];
        double S01 = Ui[0][1] + Uj[0][1], S02 = Ui[0][2] + Uj[0][2], S12 = Ui[1][2] + Uj[1][2];
        /* Cholesky, the pivot test and M = L^-1 (as normal_sums) */
        double scale = (S00 + S11 + S22) * pivot_rtol / 3.0;
        double l00 = sqrt(S00);
        double l10 = S01 / l00, l20 = S02 / l00;
        double p1 = S11 - l10 * l10;
        double l11 = sqrt(p1);
        double l21 = (S12 - l20 * l10) / l11;
        double p2 = S22 - l20 * l20 - l21 * l21;
        double l22 = sqrt(p2);
        if (!(S00 > scale && p1 > scale && p2 > scale)) {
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
            double Qi[3][3], Qj[3][3], B[3][9];
            phi_rows(M, z, Ui, Qi);
            phi_rows(M, z, Uj, Qj);
            for (int r = 0; r < 3; r++) {
                const double *mr = M[r];
                /* row r of M [s]x: (m_r x s)^T */
                double msi[3] = {mr[1] * si[2] - mr[2] * si[1], mr[2] * si[0] - mr[0] * si[2],
                                 mr[0] * si[1] - mr[1] * si[0]};
                double msj[3] = {mr[1] * sj[2] - mr[2] * sj[1], mr[2] * sj[0] - mr[0] * sj[2],
                                 mr[0] * sj[1] - mr[1] * sj[0]};
                for (int m = 0; m < 3; m++) {
                    B[r][m] = sw * (-msi[m] - Qi[r][m]);
                    B[r][3 + m] = sw * mr[m];
                    B[r][6 + m] = sw * (msj[m] - Qj[r][m]);
                }
            }
            for (int a = 0; a < 9; a++) {
                gB[a] += B[0][a] * zw[0] + B[1][a] * zw[1] + B[2][a] * zw[2];
                for (int b = a; b < 9; b++)
                    SBB[a][b] += B[0][a] * B[0][b] + B[1][a] * B[1][b] + B[2][a] * B[2][b];
            }
        }
        if (--left == 0 || j + 1 == n) {
            left = SUM_BLOCK;
            zztot += zzpart;
            zzpart = 0.0;
            for (int a = 0; a < 9; a++) {
                tB[a] += gB[a];
                gB[a] = 0.0;
                for (int b = a; b < 9; b++) {
                    TBB[a][b] += SBB[a][b];
                    SBB[a][b] = 0.0;
                }
            }
        }
    }
    Py_END_ALLOW_THREADS
    if (jacobian && bad < 0) {
        /* J's blocks: (A_i, M, A_j, -M) times (R_i, R_i, R_j, R_j); H_ab = s_a s_b D_a^T C_{c_a c_b} D_b,
         * g_a = s_a D_a^T c_{c_a}, with C, c the sums of B^T B, B^T z */
        static const int col[4] = {0, 1, 2, 1};
        static const double sgn[4] = {1.0, 1.0, 1.0, -1.0};
        double (*D[4])[3] = {Ri, Ri, Rj, Rj};
        for (int a = 0; a < 9; a++)
            for (int b = 0; b < a; b++)
                TBB[a][b] = TBB[b][a];
        double *H = Hb.buf, *g = gb.buf;
        for (int A = 0; A < 4; A++) {
            const int ca = 3 * col[A];
            for (int p = 0; p < 3; p++) {
                double acc = 0.0;
                for (int k = 0; k < 3; k++)
                    acc += D[A][k][p] * tB[ca + k];
                g[3 * A + p] = sgn[A] * acc;
            }
            for (int Bk = A; Bk < 4; Bk++) {
                const int cb = 3 * col[Bk];
                const double s = sgn[A] * sgn[Bk];
                for (int p = 0; p < 3; p++)
                    for (int q = 0; q < 3; q++) {
                        double acc = 0.0;
                        for (int k = 0; k < 3; k++)
                            for (int l = 0; l < 3; l++)
                                acc += D[A][k][p] * TBB[ca + k][cb + l] * D[Bk][l][q];
                        H[(3 * A + p) * 12 + 3 * Bk + q] = s * acc;
                    }
            }
        }
        for (int a = 0; a < 12; a++)
            for (int b = 0; b < a; b++) {
                if (a / 3 == b / 3) /* the diagonal blocks: the mean of their two triangles */
                    H[b * 12 + a] = 0.5 * (H[b * 12 + a] + H[a * 12 + b]);
                H[a * 12 + b] = H[b * 12 + a];
            }
    }
    result = Py_BuildValue("(dn)", zztot, bad);
done:
    PyBuffer_Release(&ri);
    PyBuffer_Release(&rj);
    PyBuffer_Release(&Vi);
    PyBuffer_Release(&Vj);
    PyBuffer_Release(&Rib);
    PyBuffer_Release(&tib);
    PyBuffer_Release(&Rjb);
    PyBuffer_Release(&tjb);
    PyBuffer_Release(&wb);
    PyBuffer_Release(&Hb);
    PyBuffer_Release(&gb);
    return result;
}


/* track_sums(Rs, ts, frame, order, starts, points, Ci, jacobian, H, g, F, rel_rtol, X)
 *   Rs, ts     (K, 3, 3), (K, 3) float64, C order: the poses (camera to world)
 *   frame      (M,) int64: each observation's pose
 *   order      (M,) int64: the observations grouped by landmark, landmark l's
 *              at order[starts[l]:starts[l + 1]]; starts (L + 1,) int64
 *   points     (M, 3) float64; Ci (M, 3, 3) float64: C_m^-1 (camera frame)
 *   jacobian   1: also H (the Schur complement, 6K x 6K) and g (6K,)
 *   F          scratch of at least 12 n float64, n the largest track (jacobian)
 *   X          (L, 3) float64: the eliminated landmarks, written (or an
 *              empty buffer)
 *   returns    (|z|^2, index): index -1, or the first landmark whose summed
 *              information A_l fails the condition test (linalg's
 *              relative_min_eigenvalue <= rel_rtol; nothing else is
 *              meaningful then)
 *
 * The same terms as factors.track.TrackModel (numpy), per landmark: A_l =
 * sum R C^-1 R^T, X_l = A_l^-1 sum R C^-1 R^T y, y = R p + t; per observation
 * u = R^T (X_l - t), e = u - p, |z|^2 = e^T C^-1 e, Q = [[u]x, -I],
 * H_kk += Q^T C^-1 Q, g_k += Q^T C^-1 e, F = L_A^-1 R C^-1 Q (A_l = L_A L_A^T);
 * per pair (a, b) of one landmark H_{k_a k_b} -= F_a^T F_b, from F = [E [u]x, -E],
 * E = L_A^-1 R C^-1: with M = E_a^T E_b, F_a^T F_b = [[-[u_a]x M [u_b]x, [u_a]x M],
 * [-M [u_b]x, M]]. Equal to the numpy sums to round-off, not bit for bit
 * (another order of operations). */
static PyObject *track_sums(PyObject *self, PyObject *args) {
    Py_buffer Rb, tb, fb, ob, sb, pb, cb, Hb, gb, Fb, Xb;
    int jacobian;
    double rel_rtol;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*pw*w*w*dw*", &Rb, &tb, &fb, &ob, &sb, &pb, &cb, &jacobian, &Hb, &gb,
                          &Fb, &rel_rtol, &Xb))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t d = (Py_ssize_t)sizeof(double), q = (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t K = Rb.len / (9 * d), M = fb.len / q, L = sb.len / q - 1, P = 6 * K;
    if (Rb.len != 9 * K * d || tb.len != 3 * K * d || fb.len != M * q || ob.len != M * q || L < 0
        || pb.len != 3 * M * d || cb.len != 9 * M * d || (jacobian && (Hb.len != P * P * d || gb.len != P * d))
        || (Xb.len != 0 && Xb.len != 3 * L * d)) {
        PyErr_Format(PyExc_ValueError,
                     "Expected buffers of 9K, 3K float64, M, M, L + 1 int64, 3M, 9M float64 (and 36K^2, 6K) "
                     "values, got %zd, %zd, %zd, %zd, %zd, %zd, %zd, %zd and %zd bytes",
                     Rb.len, tb.len, fb.len, ob.len, sb.len, pb.len, cb.len, Hb.len, gb.len);
        goto done;
    }
    const double *Rs = Rb.buf, *ts = tb.buf, *pts = pb.buf, *Cis = cb.buf;
    const int64_t *frame = fb.buf, *order = ob.buf, *starts = sb.buf;
    double *H = Hb.buf, *g = gb.buf, *F = Fb.buf, *Xout = Xb.len ? Xb.buf : NULL;
    const Py_ssize_t Fcap = Fb.len / (12 * d);
    double zz = 0.0;
    Py_ssize_t bad = -1;
    int err = 0;
    if (jacobian) {
        for (Py_ssize_t i = 0; i < P * P; i++)
            H[i] = 0.0;
        for (Py_ssize_t i = 0; i < P; i++)
            g[i] = 0.0;
    }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t l = 0; l < L && !err; l++) {
        const Py_ssize_t s0 = (Py_ssize_t)starts[l], s1 = (Py_ssize_t)starts[l + 1], n = s1 - s0;
        if (s0 < 0 || s1 < s0 || s1 > M || (jacobian && n > Fcap)) {
            err = 1;
            break;
        }
        double A[3][3] = {{0}}, b[3] = {0};
        for (Py_ssize_t j = s0; j < s1; j++) {
            const int64_t m = order[j];
            if (m < 0 || m >= M || frame[m] < 0 || frame[m] >= K) {
                err = 1;
                break;
            }
            const double *R = Rs + 9 * frame[m], *t = ts + 3 * frame[m], *p = pts + 3 * m, *C = Cis + 9 * m;
            double y[3], RC[3][3], Lam[3][3];
            for (int i = 0; i < 3; i++) {
                y[i] = R[3 * i] * p[0] + R[3 * i + 1] * p[1] + R[3 * i + 2] * p[2] + t[i];
                for (int c = 0; c < 3; c++)
                    RC[i][c] = R[3 * i] * C[c] + R[3 * i + 1] * C[3 + c] + R[3 * i + 2] * C[6 + c];
            }
            for (int i = 0; i < 3; i++)
                for (int c = 0; c < 3; c++)
                    Lam[i][c] = RC[i][0] * R[3 * c] + RC[i][1] * R[3 * c + 1] + RC[i][2] * R[3 * c + 2];
            for (int i = 0; i < 3; i++) {
                b[i] += Lam[i][0] * y[0] + Lam[i][1] * y[1] + Lam[i][2] * y[2];
                for (int c = 0; c < 3; c++)
                    A[i][c] += Lam[i][c];
            }
        }
        if (err)
            break;
        /* the condition test of linalg.relative_min_eigenvalue, on A / tr A */
        double tr = A[0][0] + A[1][1] + A[2][2];
        double xx = A[0][0] / tr, yy = A[1][1] / tr, zq = A[2][2] / tr;
        double xy = A[0][1] / tr, xz = A[0][2] / tr, yz = A[1][2] / tr;
        double d1 = xx, l21 = xy / xx, l31 = xz / xx, d2 = yy - l21 * xy, tt = yz - l31 * xy;
        double l32 = tt / d2, d3 = zq - l31 * xz - l32 * tt;
        double c2 = (xx * yy - xy * xy) + (xx * zq - xz * xz) + (yy * zq - yz * yz);
        double rel = (d1 * d2 * d3) / (c2 * (xx + yy + zq));
        if (!(rel > rel_rtol)) {
            bad = l;
            break;
        }
        /* A = L L^T (upper triangle), X = A^-1 b, Li = L^-1 */
        double c00 = sqrt(A[0][0]), c10 = A[0][1] / c00, c20 = A[0][2] / c00;
        double c11 = sqrt(A[1][1] - c10 * c10), c21 = (A[1][2] - c20 * c10) / c11;
        double c22 = sqrt(A[2][2] - c20 * c20 - c21 * c21);
        double w0 = b[0] / c00, w1 = (b[1] - c10 * w0) / c11, w2 = (b[2] - c20 * w0 - c21 * w1) / c22;
        double X[3];
        X[2] = w2 / c22;
        X[1] = (w1 - c21 * X[2]) / c11;
        X[0] = (w0 - c10 * X[1] - c20 * X[2]) / c00;
        if (Xout)
            for (int i = 0; i < 3; i++)
                Xout[3 * l + i] = X[i];
        double i00 = 1.0 / c00, i11 = 1.0 / c11, i22 = 1.0 / c22;
        double i10 = -c10 / (c00 * c11), i21 = -c21 / (c11 * c22), i20 = (c10 * c21 - c11 * c20) / (c00 * c11 * c22);
        for (Py_ssize_t j = s0; j < s1; j++) {
            const int64_t m = order[j];
            const int64_t k = frame[m];
            const double *R = Rs + 9 * k, *t = ts + 3 * k, *p = pts + 3 * m, *C = Cis + 9 * m;
            double dX[3] = {X[0] - t[0], X[1] - t[1], X[2] - t[2]}, u[3], e[3], w[3];
            for (int i = 0; i < 3; i++) {
                u[i] = R[i] * dX[0] + R[3 + i] * dX[1] + R[6 + i] * dX[2];
                e[i] = u[i] - p[i];
            }
            for (int i = 0; i < 3; i++)
                w[i] = C[3 * i] * e[0] + C[3 * i + 1] * e[1] + C[3 * i + 2] * e[2];
            zz += e[0] * w[0] + e[1] * w[1] + e[2] * w[2];
            if (!jacobian)
                continue;
            double Q[3][6] = {{0.0, -u[2], u[1], -1.0, 0.0, 0.0},
                              {u[2], 0.0, -u[0], 0.0, -1.0, 0.0},
                              {-u[1], u[0], 0.0, 0.0, 0.0, -1.0}};
            double CQ[3][6], G[3][3];
            for (int i = 0; i < 3; i++)
                for (int c = 0; c < 6; c++)
                    CQ[i][c] = C[3 * i] * Q[0][c] + C[3 * i + 1] * Q[1][c] + C[3 * i + 2] * Q[2][c];
            double *Hk = H + 6 * k * P + 6 * k, *gk = g + 6 * k;
            for (int a = 0; a < 6; a++) {
                gk[a] += Q[0][a] * w[0] + Q[1][a] * w[1] + Q[2][a] * w[2];
                for (int c = 0; c < 6; c++)
                    Hk[a * P + c] += Q[0][a] * CQ[0][c] + Q[1][a] * CQ[1][c] + Q[2][a] * CQ[2][c];
            }
            /* G = R C^-1 (3x3, the last three columns of R CQ with the sign
             * flipped), E = L_A^-1 G, stored with u */
            for (int i = 0; i < 3; i++)
                for (int c = 0; c < 3; c++)
                    G[i][c] = R[3 * i] * C[c] + R[3 * i + 1] * C[3 + c] + R[3 * i + 2] * C[6 + c];
            double *Fm = F + 12 * (j - s0);
            for (int c = 0; c < 3; c++) {
                Fm[c] = i00 * G[0][c];
                Fm[3 + c] = i10 * G[0][c] + i11 * G[1][c];
                Fm[6 + c] = i20 * G[0][c] + i21 * G[1][c] + i22 * G[2][c];
                Fm[9 + c] = u[c];
            }
        }
        if (!jacobian)
            continue;
        for (Py_ssize_t a = 0; a < n; a++) {
            const int64_t ka = frame[order[s0 + a]];
            const double *Ea = F + 12 * a, *ua = Ea + 9;
            for (Py_ssize_t c = a; c < n; c++) {
                const int64_t kc = frame[order[s0 + c]];
                const double *Ec = F + 12 * c, *uc = Ec + 9;
                double M[3][3], N[3][3], B[6][6];
                for (int r = 0; r < 3; r++)
                    for (int q2 = 0; q2 < 3; q2++)
                        M[r][q2] = Ea[r] * Ec[q2] + Ea[3 + r] * Ec[3 + q2] + Ea[6 + r] * Ec[6 + q2];
                for (int r = 0; r < 3; r++) { /* N = M [u_c]x */
                    N[r][0] = M[r][1] * uc[2] - M[r][2] * uc[1];
                    N[r][1] = M[r][2] * uc[0] - M[r][0] * uc[2];
                    N[r][2] = M[r][0] * uc[1] - M[r][1] * uc[0];
                }
                for (int q2 = 0; q2 < 3; q2++) { /* [u_a]x M and -[u_a]x N */
                    B[0][3 + q2] = ua[1] * M[2][q2] - ua[2] * M[1][q2];
                    B[1][3 + q2] = ua[2] * M[0][q2] - ua[0] * M[2][q2];
                    B[2][3 + q2] = ua[0] * M[1][q2] - ua[1] * M[0][q2];
                    B[0][q2] = -(ua[1] * N[2][q2] - ua[2] * N[1][q2]);
                    B[1][q2] = -(ua[2] * N[0][q2] - ua[0] * N[2][q2]);
                    B[2][q2] = -(ua[0] * N[1][q2] - ua[1] * N[0][q2]);
                }
                for (int r = 0; r < 3; r++)
                    for (int q2 = 0; q2 < 3; q2++) {
                        B[3 + r][q2] = -N[r][q2];
                        B[3 + r][3 + q2] = M[r][q2];
                    }
                double *Hac = H + 6 * ka * P + 6 * kc, *Hca = H + 6 * kc * P + 6 * ka;
                for (int r = 0; r < 6; r++)
                    for (int q2 = 0; q2 < 6; q2++) {
                        Hac[r * P + q2] -= B[r][q2];
                        if (c != a)
                            Hca[q2 * P + r] -= B[r][q2];
                    }
            }
        }
    }
    Py_END_ALLOW_THREADS
    if (err) {
        PyErr_SetString(PyExc_ValueError, "Expected starts (L + 1,) from 0 to M, non-decreasing, orders in [0, M), "
                                          "frames in [0, K) and a scratch of 12 n values for the largest track n");
        goto done;
    }
    if (jacobian && bad < 0)
        for (Py_ssize_t i = 0; i < P; i++)
            for (Py_ssize_t c = 0; c < i; c++)
                H[i * P + c] = H[c * P + i] = 0.5 * (H[i * P + c] + H[c * P + i]);
    result = Py_BuildValue("(dn)", zz, bad);
done:
    PyBuffer_Release(&Rb);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&ob);
    PyBuffer_Release(&sb);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&cb);
    PyBuffer_Release(&Hb);
    PyBuffer_Release(&gb);
    PyBuffer_Release(&Fb);
    PyBuffer_Release(&Xb);
    return result;
}

static PyMethodDef methods[] = {
    {"normal_sums", normal_sums, METH_VARARGS,
     "normal_sums(r, rp, V, Vp, R, t, sqrt_w, pose, jacobian, H, g, pivot_rtol) -> (|z|^2, bad index or -1)"},
    {"between_sums", between_sums, METH_VARARGS,
     "between_sums(ri, rj, Vi, Vj, Ri, ti, Rj, tj, sqrt_w, jacobian, H, g, pivot_rtol) -> (|z|^2, bad index or -1)"},
    {"track_sums", track_sums, METH_VARARGS,
     "track_sums(Rs, ts, frame, order, starts, points, Ci, jacobian, H, g, F, rel_rtol, X) -> (|z|^2, bad landmark or -1)"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fastnormal",
                                    "the compressed set and track factors' normal equations in one compiled pass", -1,
                                    methods};

PyMODINIT_FUNC PyInit__fastnormal(void) { return PyModule_Create(&module); }
