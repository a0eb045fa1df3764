/* The hard-bounded SQP step with the QP condensed to the N inputs and solved by DAQP.
 *
 * Glue around two casadi-generated functions of the same file (kneeaan.mpc.condensed):
 *   KN_LIN(w, p) -> (H nonzeros, ∇f, [A_k B_k] per interval, c_k, step lower/upper bounds)
 *     the QP of one Gauss–Newton iteration in the reduced (hard) layout
 *     [θ_0, θ̇_0, u_0, θ_1, θ̇_1, u_1, ..., θ_N, θ̇_N], continuity rows
 *     A_k Δx_k + B_k Δu_k − Δx_{k+1} = −c_k (checked when the code is generated);
 *   KN_FIN(w, p, Δw, λ bounds, λ continuity, QP residual) -> the step's outputs
 *     (kneeaan.mpc.sqp).
 * Between them: the affine part m of Δw = M z + m and the condensed gradient
 * Mᵀ (H m + ∇f) by forward and adjoint recursions over the intervals (H block-diagonal
 * by interval: KN_HB, checked when the code is generated); the condensed Hessian Mᵀ H M
 * is never formed: a Riccati recursion factors it and gives DAQP its inverse Cholesky
 * factor Rinv directly (kn_factor, O(N²) instead of DAQP's O(N³) Cholesky and inverse),
 * DAQP's variables being the inputs in reverse order; DAQP (its C API, a workspace
 * allocated once per memory slot, the working set started from the multipliers given as
 * input, i.e. from the previous solution's active set) on the input bounds and the state
 * rows active in that warm start, again with the rows its solution violates added until
 * none is; then the step by the forward recursion and the multipliers of the continuity
 * rows by the backward recursion of the stationarity in the states.
 *
 * The step is three phases (real-time iteration's preparation and feedback): kn_prepare,
 * everything that does not depend on the measured state p[0], p[1] (the linearisation at
 * the shifted plan, the Riccati factors and Rinv, the warm start's working set and its
 * state rows); kn_feedback, from the measured state to the first move (the affine part,
 * the condensed gradient, the bounds' d, DAQP); kn_finish, the multipliers and the
 * generated outputs. KN_FN runs the three in a row; KN_FN_prepare, _feedback and _complete
 * run them one at a time, so that a control loop runs only the feedback between a reading
 * and its command. The prelude written by kneeaan.mpc.condensed defines the KN_* sizes,
 * names, index tables and the positions of the values kn_feedback reads and writes.
 */
#include <stdlib.h>
#include <string.h>
#include <math.h>
#include <daqp/api.h>
#include <daqp/daqp.h>
#include <daqp/utils.h>

#define KN_CAT2(a, b) a##b
#define KN_CAT(a, b) KN_CAT2(a, b)
#define KN_NG (2 * KN_N)       /* continuity rows */
#define KN_NC (3 * KN_N)       /* DAQP constraints of the full QP: N bounds, 2N rows */
#define KN_MAX_MEM 256

/* index of θ_k (and θ̇_k = +1) and of u_k in the reduced layout */
#define KN_X(k) (3 * (k))
#define KN_U(k) (3 * (k) + 2)

int KN_LIN(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int KN_FIN(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

typedef struct {
    /* linearisation */
    casadi_real hnz[KN_NNZ_H], grad[KN_NR], ab[6 * KN_N], c[KN_NG], lb[KN_NR], ub[KN_NR];
    /* the affine part m of Δw = M z + m, H m + ∇f, and the Riccati factors per interval:
     * feedback K_k, closed loop A_k + B_k K_k (column-major), 1/d_k with
     * d_k² = R_k + B_kᵀ P_{k+1} B_k, and B_k / d_k */
    casadi_real m[KN_NR], y[KN_NR], K[2 * KN_N], Acl[4 * KN_N], inv_d[KN_N], Bd[2 * KN_N];
    /* Rinv's rows before DAQP's normalisation (packed as its Rinv), for v = Rinvᵀ f */
    casadi_real rinv_raw[KN_N * (KN_N + 1) / 2];
    /* kn_prepare's outcome (0: prepared, for one kn_feedback), whether kn_feedback
     * succeeded since (for one kn_finish), and the sum of kn_finish's inputs it made */
    int prepared_rc, fed_back;
    casadi_real prepared_probe;
    /* the QP for DAQP, inputs in reverse order (DAQP variable i is u_{N-1-i}): the input
     * bounds, then the state rows in `rows` (in that order), the first n_ldp of them
     * already in DAQP's LDP */
    c_float f[KN_N], blower[KN_NC], bupper[KN_NC];
    c_float row_lower[KN_NG], row_upper[KN_NG];
    int sense[KN_NC], rows[KN_NG], n_rows, n_ldp, in_qp[KN_NG], zero_row[KN_NG];
    c_float x[KN_N], lam[KN_NC];
    DAQPProblem qp;
    DAQPWorkspace work;
    DAQPSettings settings;
    int ready;
    /* expansion */
    casadi_real step[KN_NR], lam_x[KN_NR], lam_a[KN_NG], r[KN_NR], violation;
    /* work of the generated functions */
    const casadi_real* arg[KN_SZ_ARG];
    casadi_real* res[KN_SZ_RES];
    casadi_int iw[KN_SZ_IW + 1];
    casadi_real w[KN_SZ_W + 1];
} kn_slot;

/* memory slots: allocated by _checkout, marked free by _release and then reused */
static kn_slot* kn_slots[KN_MAX_MEM];
static int kn_used[KN_MAX_MEM];

static void kn_setup(kn_slot* s) {
    DAQPProblem* qp = &s->qp;
    c_float* H = (c_float*) calloc(KN_N * KN_N, sizeof(c_float));
    c_float* A = (c_float*) calloc(KN_NG * KN_N, sizeof(c_float));
    int i;
    if (!H || !A) {
        free(H);
        free(A);
        return;
    }
    s->prepared_rc = 1;  /* nothing prepared yet */
    daqp_default_settings(&s->settings);
    s->settings.primal_tol = KN_PRIMAL_TOL;
    s->settings.iter_limit = KN_ITER_LIMIT;
    /* a positive definite placeholder with every row: setup_daqp allocates for the
     * largest QP (3N constraints); not diagonal, so that DAQP keeps a dense Rinv. The
     * LDP (Rinv, M, v, d, scaling) is then written by kn_factor and kn_row_ldp on every
     * solve: H and A are never read again */
    for (i = 0; i < KN_N; ++i) H[i * KN_N + i] = 2.0;
    for (i = 0; i + 1 < KN_N; ++i) H[i * KN_N + i + 1] = 0.5;
    for (i = 0; i < KN_NG; ++i) A[i * KN_N + i / 2] = 1.0;
    for (i = 0; i < KN_NC; ++i) {
        s->blower[i] = -DAQP_INF;
        s->bupper[i] = DAQP_INF;
    }
    qp->n = KN_N; qp->m = KN_NC; qp->ms = KN_N;
    qp->H = H; qp->f = s->f; qp->A = A;
    qp->blower = s->blower; qp->bupper = s->bupper; qp->sense = s->sense;
    s->work.settings = &s->settings;
    s->work.bnb = NULL;
    /* the buffers kn_factor and kn_row_ldp write (a dense Rinv, v, M, scaling) */
    s->ready = setup_daqp(qp, &s->work, NULL) >= 0 && s->work.Rinv != NULL
               && s->work.v != NULL && s->work.M != NULL && s->work.scaling != NULL;
    qp->H = NULL;
    qp->A = NULL;
    free(H);
    free(A);
}

/* DAQP's working set from the signs of multipliers (casadi's convention: λ < 0 at a
 * lower bound, λ > 0 at an upper bound). */
static int kn_sense(casadi_real lam) {
    return lam < 0 ? (ACTIVE | LOWER) : (lam > 0 ? ACTIVE : 0);
}

#define KN_REV(k) (KN_N - 1 - (k))  /* DAQP's variable of u_k, and u of DAQP's k */
/* entry t of H by the stage-block table (KN_HB: -1 where H is structurally zero) */
#define KN_HV(t) (KN_HB[t] < 0 ? 0.0 : s->hnz[KN_HB[t]])

/* The condensed Hessian's factor by the Riccati recursion of the homogeneous problem
 * (x_0 = 0, inputs z): ½ zᵀ H_c z = ½ Σ_k d_k² (z_k − K_k x_k)², so H_c = Wᵀ W with
 * (W z)_k = d_k (z_k − K_k x_k), lower triangular; W⁻¹ is the closed loop driven by v,
 * z_k = v_k / d_k + K_k x_k. With the inputs in reverse order W becomes upper triangular:
 * DAQP's R (H = Rᵀ R), and W⁻¹ its Rinv. Row REV(k) of Rinv is row k of W⁻¹,
 * K_k Φcl(k, i+1) B_i / d_i for i < k (Φcl: the closed loop's transition), by the
 * adjoint recursion; kept as it is (rinv_raw, for kn_bounds_d's v) and normalised as
 * DAQP's normalize_Rinv would (its scaling: the rows' inverse norms). O(N²), where
 * DAQP's own Cholesky and inverse of H_c are O(N³). Nothing here depends on the measured
 * state. 0 on success, 1 if some d_k² is not positive (H_c not positive definite). */
static int kn_factor(kn_slot* s) {
    const int n = KN_N;
    DAQPWorkspace* work = &s->work;
    c_float *rinv = work->Rinv, *scaling = work->scaling;
    casadi_real p00, p01, p11, pb0, pb1, re, g0, g1, k0, k1, l0, l1, t0, e, sum;
    casadi_real pa00, pa01, pa10, pa11;
    int k, i, a, j;
    p00 = KN_HV(9 * n); p01 = KN_HV(9 * n + 1); p11 = KN_HV(9 * n + 4);
    for (k = n - 1; k >= 0; --k) {
        const casadi_real* ab = s->ab + 6 * k;  /* A_k column-major, then B_k */
        const int t = 9 * k;                     /* block [θ_k, θ̇_k, u_k]² of H */
        pb0 = p00 * ab[4] + p01 * ab[5];
        pb1 = p01 * ab[4] + p11 * ab[5];
        re = KN_HV(t + 8) + ab[4] * pb0 + ab[5] * pb1;
        if (!(re > 0.0 && re < INFINITY)) return 1;
        g0 = KN_HV(t + 2) + ab[0] * pb0 + ab[1] * pb1;
        g1 = KN_HV(t + 5) + ab[2] * pb0 + ab[3] * pb1;
        k0 = -g0 / re; k1 = -g1 / re;
        s->K[2 * k] = k0; s->K[2 * k + 1] = k1;
        s->inv_d[k] = 1.0 / sqrt(re);
        s->Bd[2 * k] = ab[4] * s->inv_d[k];
        s->Bd[2 * k + 1] = ab[5] * s->inv_d[k];
        s->Acl[4 * k] = ab[0] + ab[4] * k0;
        s->Acl[4 * k + 1] = ab[1] + ab[5] * k0;
        s->Acl[4 * k + 2] = ab[2] + ab[4] * k1;
        s->Acl[4 * k + 3] = ab[3] + ab[5] * k1;
        if (k == 0) break;  /* P_0 is not needed: x_0 is fixed */
        pa00 = p00 * ab[0] + p01 * ab[1]; pa10 = p01 * ab[0] + p11 * ab[1];
        pa01 = p00 * ab[2] + p01 * ab[3]; pa11 = p01 * ab[2] + p11 * ab[3];
        p00 = KN_HV(t) + ab[0] * pa00 + ab[1] * pa10 - g0 * g0 / re;
        p01 = KN_HV(t + 1) + ab[0] * pa01 + ab[1] * pa11 - g0 * g1 / re;
        p11 = KN_HV(t + 4) + ab[2] * pa01 + ab[3] * pa11 - g1 * g1 / re;
    }
    for (a = 0; a < n; ++a) {
        casadi_real* raw = s->rinv_raw + KN_RINV_ROW[a];
        c_float* row = rinv + KN_RINV_ROW[a];
        k = KN_REV(a);
        e = s->inv_d[k];
        raw[0] = e;
        sum = e * e;
        l0 = s->K[2 * k]; l1 = s->K[2 * k + 1];
        for (i = k - 1, j = 1; i >= 0; --i, ++j) {
            const casadi_real *bd = s->Bd + 2 * i, *acl = s->Acl + 4 * i;
            e = l0 * bd[0] + l1 * bd[1];
            raw[j] = e;
            sum += e * e;
            t0 = l0 * acl[0] + l1 * acl[1];
            l1 = l0 * acl[2] + l1 * acl[3];
            l0 = t0;
        }
        scaling[a] = 1.0 / sqrt(sum);
        for (j = 0; j < n - a; ++j) row[j] = raw[j] * scaling[a];
    }
    return 0;
}

/* What DAQP's update_v and update_d would compute on the input bounds from the gradient
 * f (which depends on the measured state): v = Rinvᵀ f with Rinv as factored, then
 * d = b·scaling + Rinv v with the normalised rows. O(N²). */
static void kn_bounds_d(kn_slot* s) {
    const int n = KN_N;
    DAQPWorkspace* work = &s->work;
    c_float* v = work->v;
    casadi_real fa, sum;
    int a, j;
    for (a = 0; a < n; ++a) v[a] = 0.0;
    for (a = 0; a < n; ++a) {
        const casadi_real* raw = s->rinv_raw + KN_RINV_ROW[a];
        fa = s->f[a];
        for (j = 0; j < n - a; ++j) v[a + j] += fa * raw[j];
    }
    for (a = 0; a < n; ++a) {
        const c_float* row = work->Rinv + KN_RINV_ROW[a];
        const c_float sc = work->scaling[a];
        for (j = 0, sum = 0.0; j < n - a; ++j) sum += row[j] * v[a + j];
        work->dupper[a] = s->bupper[a] * sc + sum;
        work->dlower[a] = s->blower[a] * sc + sum;
    }
}

/* State row r of the QP (q = rows[r]: x_j, j = q/2 + 1, component c = q%2) into DAQP's
 * LDP, the part that does not depend on the measured state: its row of M = A Rinv, the
 * state's response to the whitened inputs, e_cᵀ Φcl(j, i+1) B_i / d_i for i < j, by the
 * adjoint recursion; normalised (DAQP's normalize_M; a zero row is flagged, and ignored
 * by kn_daqp). */
static void kn_row_m(kn_slot* s, int r) {
    const int n = KN_N, q = s->rows[r], jx = q / 2 + 1, ic = n + r;
    DAQPWorkspace* work = &s->work;
    c_float* row = work->M + r * n;
    casadi_real l0 = q % 2 == 0, l1 = q % 2 == 1, t0, e, sum = 0.0, sc;
    int i;
    for (i = jx; i < n; ++i) row[KN_REV(i)] = 0.0;
    for (i = jx - 1; i >= 0; --i) {
        const casadi_real *bd = s->Bd + 2 * i, *acl = s->Acl + 4 * i;
        e = l0 * bd[0] + l1 * bd[1];
        row[KN_REV(i)] = e;
        sum += e * e;
        t0 = l0 * acl[0] + l1 * acl[1];
        l1 = l0 * acl[2] + l1 * acl[3];
        l0 = t0;
    }
    s->zero_row[r] = sum < s->settings.zero_tol;
    if (s->zero_row[r]) return;
    sc = 1.0 / sqrt(sum);
    work->scaling[ic] = sc;
    for (i = 0; i < n; ++i) row[i] *= sc;
}

/* State row r's d = b·scaling + M v (after kn_bounds_d: v). */
static void kn_row_d(kn_slot* s, int r) {
    const int n = KN_N, ic = n + r;
    DAQPWorkspace* work = &s->work;
    const c_float* row = work->M + r * n;
    const c_float sc = work->scaling[ic];
    casadi_real sum = 0.0;
    int i;
    for (i = 0; i < n; ++i) sum += row[i] * work->v[i];
    work->dupper[ic] = s->bupper[ic] * sc + sum;
    work->dlower[ic] = s->blower[ic] * sc + sum;
}

/* Put state row q into the QP as its last row with this working-set sense (its bounds by
 * kn_row_bounds, its LDP row in kn_daqp). */
static void kn_add_row(kn_slot* s, int q, int sense) {
    const int i = s->n_rows++;
    s->sense[KN_N + i] = sense;
    s->rows[i] = q;
    s->in_qp[q] = 1;
}

/* The bounds of the QP's state row i, from row_lower/row_upper. */
static void kn_row_bounds(kn_slot* s, int i) {
    s->blower[KN_N + i] = s->row_lower[s->rows[i]];
    s->bupper[KN_N + i] = s->row_upper[s->rows[i]];
}

/* Solve the QP of slot s with the rows added so far, from the working set in s->sense.
 * `fresh`: the gradient and bounds are new (the first solve of a step: v and every d are
 * computed); else rows were only added (their LDP rows are written). The LDP is written
 * as DAQP's update_ldp would (sense, Rinv, M, v, d, the check of the bounds), from the
 * Riccati factors (kn_factor) instead of a Cholesky factorisation. 0 on success. */
static int kn_daqp(kn_slot* s, int fresh) {
    DAQPResult result;
    DAQPWorkspace* work = &s->work;
    int i;
    c_float diff;
    s->qp.m = work->m = KN_N + s->n_rows;
    for (i = 0; i < s->qp.m; ++i) work->sense[i] = s->sense[i];
    if (fresh) kn_bounds_d(s);
    for (i = 0; i < s->n_ldp; ++i) {  /* rows whose M row is written */
        if (s->zero_row[i]) work->sense[KN_N + i] = IMMUTABLE;  /* ignored */
        else if (fresh) kn_row_d(s, i);
    }
    for (; s->n_ldp < s->n_rows; ++s->n_ldp) {  /* rows new to the QP */
        kn_row_m(s, s->n_ldp);
        if (s->zero_row[s->n_ldp]) work->sense[KN_N + s->n_ldp] = IMMUTABLE;
        else kn_row_d(s, s->n_ldp);
    }
    for (i = 0; i < s->qp.m; ++i) {  /* update_ldp's check of the bounds */
        if (work->sense[i] & IMMUTABLE) continue;
        diff = s->bupper[i] - s->blower[i];
        if (diff < -s->settings.primal_tol) return 1;  /* infeasible */
        if (diff < s->settings.zero_tol) work->sense[i] |= ACTIVE + IMMUTABLE;
    }
    work->reuse_ind = 0;
    reset_daqp_workspace(work);
    if (activate_constraints(work) < 0) {  /* an over-determined warm start: start cold */
        for (i = 0; i < s->qp.m; ++i) s->sense[i] = 0;
        update_ldp(UPDATE_sense, work);
        reset_daqp_workspace(work);
    }
    result.x = s->x;
    result.lam = s->lam;
    daqp_solve(&result, work);
    /* the iteration limit is the tick's, over all runs: what is left for the next one */
    s->settings.iter_limit -= work->iterations - 1;
    return result.exitflag == EXIT_OPTIMAL ? 0 : 1;
}

/* The step of DAQP's solution, by the forward recursion of the continuity rows. */
static void kn_expand(kn_slot* s) {
    casadi_real a0, a1, u;
    int k;
    s->step[KN_X(0)] = s->m[KN_X(0)];
    s->step[KN_X(0) + 1] = s->m[KN_X(0) + 1];
    for (k = 0; k < KN_N; ++k) {
        const casadi_real* ab = s->ab + 6 * k;
        a0 = s->step[KN_X(k)]; a1 = s->step[KN_X(k) + 1];
        u = s->x[KN_REV(k)];
        s->step[KN_U(k)] = u;
        s->step[KN_X(k + 1)] = ab[0] * a0 + ab[2] * a1 + ab[4] * u + s->c[2 * k];
        s->step[KN_X(k + 1) + 1] = ab[1] * a0 + ab[3] * a1 + ab[5] * u + s->c[2 * k + 1];
    }
}

/* The step of the QP's solution; the state rows it violates go into the QP (0: none,
 * it is solved). */
static int kn_add_violated(kn_slot* s) {
    int q, r, added = 0;
    kn_expand(s);
    for (q = 0; q < KN_NG; ++q) {
        if (s->in_qp[q]) continue;
        r = KN_X(q / 2 + 1) + q % 2;
        if (s->step[r] > s->ub[r] + KN_PRIMAL_TOL || s->step[r] < s->lb[r] - KN_PRIMAL_TOL) {
            kn_add_row(s, q, 0);
            kn_row_bounds(s, s->n_rows - 1);
            added = 1;
        }
    }
    return added;
}

/* Preparation, the part of a step that does not depend on the measured state
 * (p[0], p[1]): the linearisation at w, the Riccati factors and Rinv, the input bounds,
 * the working set of the warm start and the M rows of the state rows it has active.
 * Its outcome (a failed factorisation) is the next kn_feedback's. */
static void kn_prepare(kn_slot* s, const casadi_real** arg) {
    const int n = KN_N, nr = KN_NR;
    const casadi_real *w_in = arg[0], *lam_w_in = arg[1], *lam_g_in = arg[2], *p_in = arg[3];
    casadi_real probe = 0.0;
    int i, k, q;

    s->prepared_rc = 1;
    /* the linearisation (its bounds of the measured state's step: kn_feedback's) */
    s->arg[0] = w_in; s->arg[1] = p_in;
    s->res[0] = s->hnz; s->res[1] = s->grad; s->res[2] = s->ab; s->res[3] = s->c;
    s->res[4] = s->lb; s->res[5] = s->ub;
    if (KN_LIN(s->arg, s->res, s->iw, s->w, 0)) return;
    if (kn_factor(s)) return;
    /* the input bounds, and the state rows the warm start has active */
    for (k = 0; k < n; ++k) {
        s->blower[KN_REV(k)] = s->lb[KN_U(k)];
        s->bupper[KN_REV(k)] = s->ub[KN_U(k)];
        s->sense[KN_REV(k)] = kn_sense(lam_w_in[KN_WS_U[k]]);
    }
    s->n_rows = 0;
    for (q = 0; q < KN_NG; ++q) {
        s->in_qp[q] = 0;
        i = kn_sense(lam_g_in[KN_WS_XLO[q]] + lam_g_in[KN_WS_XUP[q]]);
        if (i) kn_add_row(s, q, i);
    }
    for (s->n_ldp = 0; s->n_ldp < s->n_rows; ++s->n_ldp) kn_row_m(s, s->n_ldp);
    /* every input of kn_finish that is not the QP's solution: finite or not */
    for (i = 0; i < KN_NNZ_H; ++i) probe += s->hnz[i];
    for (i = 0; i < nr; ++i) probe += s->grad[i];
    for (i = 0; i < KN_NW; ++i) probe += w_in[i];
    for (i = 0; i < 6 * n; ++i) probe += s->ab[i];
    s->prepared_probe = probe;
    s->prepared_rc = 0;
}

/* Feedback, from the measured state p[0], p[1] to the first move: the affine part m of
 * the step and the condensed gradient, the state rows' bounds, DAQP (again with the rows
 * its solution violates), the QP's residual. What the tick needs of the outputs is
 * written into res: the first move (w_new[2], projected onto the input box), and info's
 * QP residual, dual ratio and a probe that is non-finite iff some input of kn_finish
 * is. 0 on success. */
static int kn_feedback(kn_slot* s, const casadi_real** arg, casadi_real** res) {
    const int n = KN_N, nr = KN_NR;
    const casadi_real *w_in = arg[0], *p_in = arg[3];
    casadi_real *m = s->m, *y = s->y, *info = res[4];
    int i, k, q, r, col;
    casadi_real v, a0, a1, t0, probe, dual;

    if (s->prepared_rc) return 1;
    s->prepared_rc = 1;  /* one feedback per preparation: it changes the working set */
    s->fed_back = 0;
    /* the measured state's step, fixed: as the linearisation's bounds would give it */
    s->lb[KN_X(0)] = s->ub[KN_X(0)] = p_in[0] - w_in[KN_W_X0];
    s->lb[KN_X(0) + 1] = s->ub[KN_X(0) + 1] = p_in[1] - w_in[KN_W_X0 + 1];
    /* m: the step with all inputs zero */
    m[KN_X(0)] = s->lb[KN_X(0)];
    m[KN_X(0) + 1] = s->lb[KN_X(0) + 1];
    for (k = 0; k < n; ++k) {
        const casadi_real* ab = s->ab + 6 * k;
        a0 = m[KN_X(k)]; a1 = m[KN_X(k) + 1];
        m[KN_U(k)] = 0.0;
        m[KN_X(k + 1)] = ab[0] * a0 + ab[2] * a1 + s->c[2 * k];
        m[KN_X(k + 1) + 1] = ab[1] * a0 + ab[3] * a1 + s->c[2 * k + 1];
    }
    /* the condensed gradient Mᵀ (H m + ∇f), by the adjoint recursion */
    memcpy(y, s->grad, sizeof(s->y));
    for (col = 0; col < nr; ++col)
        for (q = KN_H_COLIND[col]; q < KN_H_COLIND[col + 1]; ++q)
            y[KN_H_ROW[q]] += s->hnz[q] * m[col];
    a0 = y[KN_X(n)]; a1 = y[KN_X(n) + 1];
    for (k = n - 1; k >= 0; --k) {
        const casadi_real* ab = s->ab + 6 * k;
        s->f[KN_REV(k)] = y[KN_U(k)] + ab[4] * a0 + ab[5] * a1;
        t0 = y[KN_X(k)] + ab[0] * a0 + ab[1] * a1;
        a1 = y[KN_X(k) + 1] + ab[2] * a0 + ab[3] * a1;
        a0 = t0;
    }
    /* the state rows' bounds (all: kn_add_violated may add any row) */
    for (q = 0; q < KN_NG; ++q) {
        r = KN_X(q / 2 + 1) + q % 2;
        v = s->lb[r] - m[r];
        s->row_lower[q] = v < -DAQP_INF ? -DAQP_INF : v;
        v = s->ub[r] - m[r];
        s->row_upper[q] = v > DAQP_INF ? DAQP_INF : v;
    }
    for (i = 0; i < s->n_rows; ++i) kn_row_bounds(s, i);
    /* DAQP on these; while its solution violates a state row, again with those rows
     * added (from the solution's working set). A relaxation's solution that satisfies
     * every row is the QP's solution. Rows only come in: at most 2N + 1 solves, and
     * KN_ITER_LIMIT DAQP iterations in all. The last check leaves the step in s->step. */
    s->settings.iter_limit = KN_ITER_LIMIT;
    if (kn_daqp(s, 1)) return 1;
    while (kn_add_violated(s)) {
        if (s->settings.iter_limit <= 1) return 1;  /* no iteration left */
        for (i = 0; i < s->work.m; ++i) s->sense[i] = kn_sense(s->lam[i]);
        if (kn_daqp(s, 0)) return 1;
    }

    /* the QP's largest residual: bounds of the step (the continuity rows hold by
     * construction, up to rounding) */
    s->violation = 0.0;
    for (r = 0; r < nr; ++r) {
        v = s->lb[r] - s->step[r];
        if (v > s->violation) s->violation = v;
        v = s->step[r] - s->ub[r];
        if (v > s->violation) s->violation = v;
    }
    if (s->violation != s->violation) s->violation = INFINITY;  /* NaN */

    /* what the tick needs before kn_finish: kneeaan.mpc.sqp's values, computed alike */
    probe = s->prepared_probe + s->violation;
    for (r = 0; r < nr; ++r) probe += s->step[r];
    for (i = 0; i < s->work.m; ++i) probe += s->lam[i];
    dual = 0.0;
    for (i = 0; i < s->n_rows; ++i) {
        v = fabs(s->lam[n + i]);
        if (v > dual) dual = v;
    }
    info[KN_INFO_PROBE] = probe;
    info[KN_INFO_QP_VIOLATION] = s->violation;
    info[KN_INFO_DUAL_RATIO] = dual / p_in[KN_P_RHO];
    res[0][KN_W_U0] = fmin(fmax(w_in[KN_W_U0] + s->step[KN_U(0)], p_in[KN_P_TAU_MIN]),
                           p_in[KN_P_TAU_MAX]);
    s->fed_back = 1;
    return 0;
}

/* The outputs of the step (kneeaan.mpc.sqp's hard_outputs) from kn_feedback's solution:
 * the bound multipliers, those of the continuity rows by the backward recursion of the
 * stationarity in the states, then the generated KN_FIN (projection, soft layout, shift,
 * cost, info). 0 on success. */
static int kn_finish(kn_slot* s, const casadi_real** arg, casadi_real** res) {
    const int n = KN_N, nr = KN_NR;
    const casadi_real *w_in = arg[0], *p_in = arg[3];
    int i, k, q, r, col;
    casadi_real a0, a1;

    if (!s->fed_back) return 1;  /* no solution to finish */
    s->fed_back = 0;
    /* bound multipliers; the stationarity residual H Δw + ∇f + λ without the rows */
    memset(s->lam_x, 0, sizeof(s->lam_x));
    for (k = 0; k < n; ++k) s->lam_x[KN_U(k)] = s->lam[KN_REV(k)];
    for (i = 0; i < s->n_rows; ++i) {
        q = s->rows[i];
        s->lam_x[KN_X(q / 2 + 1) + q % 2] = s->lam[n + i];
    }
    memcpy(s->r, s->grad, sizeof(s->r));
    for (col = 0; col < nr; ++col)
        for (q = KN_H_COLIND[col]; q < KN_H_COLIND[col + 1]; ++q)
            s->r[KN_H_ROW[q]] += s->hnz[q] * s->step[col];
    for (r = 0; r < nr; ++r) s->r[r] += s->lam_x[r];
    /* continuity multipliers: λ_{N-1} = r(x_N), λ_k = r(x_{k+1}) + A_{k+1}ᵀ λ_{k+1} */
    s->lam_a[2 * n - 2] = s->r[KN_X(n)];
    s->lam_a[2 * n - 1] = s->r[KN_X(n) + 1];
    for (k = n - 2; k >= 0; --k) {
        const casadi_real* ab = s->ab + 6 * (k + 1);
        a0 = s->lam_a[2 * k + 2]; a1 = s->lam_a[2 * k + 3];
        s->lam_a[2 * k] = s->r[KN_X(k + 1)] + ab[0] * a0 + ab[1] * a1;
        s->lam_a[2 * k + 1] = s->r[KN_X(k + 1) + 1] + ab[2] * a0 + ab[3] * a1;
    }
    /* the measured state's bound multiplier closes the stationarity in x_0 */
    a0 = s->lam_a[0]; a1 = s->lam_a[1];
    s->lam_x[KN_X(0)] = -(s->r[KN_X(0)] + s->ab[0] * a0 + s->ab[1] * a1);
    s->lam_x[KN_X(0) + 1] = -(s->r[KN_X(0) + 1] + s->ab[2] * a0 + s->ab[3] * a1);

    s->arg[0] = w_in; s->arg[1] = p_in; s->arg[2] = s->step; s->arg[3] = s->lam_x;
    s->arg[4] = s->lam_a; s->arg[5] = &s->violation;
    for (i = 0; i < 5; ++i) s->res[i] = res[i];
    return KN_FIN(s->arg, s->res, s->iw, s->w, 0) ? 1 : 0;
}

/* One whole step: exactly the three phases of a prepared one, in a row. */
static int kn_evaluate(kn_slot* s, const casadi_real** arg, casadi_real** res) {
    kn_prepare(s, arg);
    if (kn_feedback(s, arg, res)) return 1;
    return kn_finish(s, arg, res);
}

static kn_slot* kn_slot_of(int mem) {
    if (mem < 0 || mem >= KN_MAX_MEM || !kn_used[mem] || !kn_slots[mem]->ready) return NULL;
    return kn_slots[mem];
}

CASADI_SYMBOL_EXPORT int KN_FN(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                               casadi_real* w, int mem) {
    kn_slot* s = kn_slot_of(mem);
    (void)iw; (void)w;
    return s ? kn_evaluate(s, arg, res) : 1;
}

/* The step in three calls on the same memory slot and buffers (kneeaan.mpc.solver: the
 * preparation after a tick's command, the feedback at the next reading, the finish after
 * its command). Between _prepare and _feedback only p[0], p[1] may change, and nothing
 * between _feedback and _complete (the outputs' cost reads p). Each preparation serves
 * one _feedback, and a _feedback that returned 0 one _complete: out of that order they
 * return 1. */
CASADI_SYMBOL_EXPORT int KN_CAT(KN_FN, _prepare)(const casadi_real** arg, casadi_real** res,
                                                casadi_int* iw, casadi_real* w, int mem) {
    kn_slot* s = kn_slot_of(mem);
    (void)res; (void)iw; (void)w;
    if (!s) return 1;
    kn_prepare(s, arg);
    return 0;
}

CASADI_SYMBOL_EXPORT int KN_CAT(KN_FN, _feedback)(const casadi_real** arg, casadi_real** res,
                                                 casadi_int* iw, casadi_real* w, int mem) {
    kn_slot* s = kn_slot_of(mem);
    (void)iw; (void)w;
    return s ? kn_feedback(s, arg, res) : 1;
}

CASADI_SYMBOL_EXPORT int KN_CAT(KN_FN, _complete)(const casadi_real** arg, casadi_real** res,
                                               casadi_int* iw, casadi_real* w, int mem) {
    kn_slot* s = kn_slot_of(mem);
    (void)iw; (void)w;
    return s ? kn_finish(s, arg, res) : 1;
}

CASADI_SYMBOL_EXPORT int KN_CAT(KN_FN, _checkout)(void) {
    int mem;
    for (mem = 0; mem < KN_MAX_MEM && kn_used[mem]; ++mem) {}
    if (mem == KN_MAX_MEM) return -1;
    if (!kn_slots[mem]) {
        kn_slots[mem] = (kn_slot*) calloc(1, sizeof(kn_slot));
        if (!kn_slots[mem]) return -1;
        kn_setup(kn_slots[mem]);
    }
    kn_used[mem] = 1;
    return mem;
}

CASADI_SYMBOL_EXPORT void KN_CAT(KN_FN, _release)(int mem) {
    if (mem >= 0 && mem < KN_MAX_MEM) kn_used[mem] = 0;
}
CASADI_SYMBOL_EXPORT void KN_CAT(KN_FN, _incref)(void) {}
CASADI_SYMBOL_EXPORT void KN_CAT(KN_FN, _decref)(void) {}
CASADI_SYMBOL_EXPORT casadi_int KN_CAT(KN_FN, _n_in)(void) { return 4; }
CASADI_SYMBOL_EXPORT casadi_int KN_CAT(KN_FN, _n_out)(void) { return 5; }

CASADI_SYMBOL_EXPORT int KN_CAT(KN_FN, _work)(casadi_int* sz_arg, casadi_int* sz_res,
                                             casadi_int* sz_iw, casadi_int* sz_w) {
    if (sz_arg) *sz_arg = 4;
    if (sz_res) *sz_res = 5;
    if (sz_iw) *sz_iw = 0;
    if (sz_w) *sz_w = 0;
    return 0;
}
