/* Exact projection onto a convex polygon: the compiled form of ecu/controllers/qp2d.py.

   minimise |z - z0|^2  subject to  A[i] . z >= c[i], i = 0..m-1 (unit rows, A row-major (m, 2)).

   The optimum is z0 (feasible), the foot of the perpendicular from z0 onto a row violated at z0,
   or the intersection of two rows' lines of which at least one is violated at z0 (qp2d.py's
   docstring has the KKT argument). It is the nearest feasible candidate: candidates are only
   checked for feasibility when nearer than the best feasible one found so far.

   qp2d_project returns the number of candidates checked for feasibility (0: z0 is feasible) and
   writes the solution to out; it returns -(checked + 1) when no candidate is feasible (an empty
   polygon). qp2d_filter_solve is the whole exact step of the HOCBF filter in one call (see there). */
#include <math.h>

#define DET_EPS 1e-12

static int feasible(int m, const double *A, const double *c, double x, double y, double tol) {
    for (int i = 0; i < m; ++i)
        if (A[2 * i] * x + A[2 * i + 1] * y < c[i] - tol) return 0;
    return 1;
}

__attribute__((visibility("default")))
int qp2d_project(int m, const double *A, const double *c, const double *z0, double tol, double *out) {
    const double x0 = z0[0], y0 = z0[1];
    int checked = 0, found = 0, any_violated = 0;
    double best_d2 = INFINITY, bx = x0, by = y0;
    /* feet of the perpendiculars onto the violated rows */
    for (int i = 0; i < m; ++i) {
        const double r = c[i] - (A[2 * i] * x0 + A[2 * i + 1] * y0);
        if (!(r > tol)) continue;
        any_violated = 1;
        const double d2 = r * r;
        if (d2 >= best_d2) continue;
        const double fx = x0 + r * A[2 * i], fy = y0 + r * A[2 * i + 1];
        ++checked;
        if (feasible(m, A, c, fx, fy, tol)) { best_d2 = d2; bx = fx; by = fy; found = 1; }
    }
    if (!any_violated) { out[0] = x0; out[1] = y0; return 0; }
    /* vertices: each violated row with every other row, nearer than the best so far */
    for (int i = 0; i < m; ++i) {
        const double ax = A[2 * i], ay = A[2 * i + 1];
        if (!(c[i] - (ax * x0 + ay * y0) > tol)) continue;
        for (int j = 0; j < m; ++j) {
            if (j == i) continue;
            const double bxj = A[2 * j], byj = A[2 * j + 1];
            const double det = ax * byj - ay * bxj;
            if (fabs(det) <= DET_EPS) continue;
            const double vx = (c[i] * byj - c[j] * ay) / det;
            const double vy = (ax * c[j] - bxj * c[i]) / det;
            const double d2 = (vx - x0) * (vx - x0) + (vy - y0) * (vy - y0);
            if (!(d2 < best_d2)) continue;  /* also drops non-finite vertices */
            ++checked;
            if (feasible(m, A, c, vx, vy, tol)) { best_d2 = d2; bx = vx; by = vy; found = 1; }
        }
    }
    if (!found) return -(checked + 1);
    out[0] = bx; out[1] = by;
    return checked;
}

/* The HOCBF filter's exact step (hocbf_filter.HocbfSafetyFilter._finish_exact) in one call:

   rows G u >= b (k, 2) in u = [a, w]; p = [scale_a, scale_w, lo_a, lo_w, hi_a, hi_w, u_a, u_w].
   In z = S u the rows G S^-1 are scaled to unit norm (rows of norm <= norm_eps are left out, the
   caller has checked that they hold), the input bounds become four more rows, and z0 = S u_nom is
   projected. work holds 3 (k + 4) doubles. out = [x_a, x_w, n_active, min_slack, rows used]: the
   solution saturated to the bounds, x = clip(z / S, lo, hi), the barrier rows within
   10 feas_tol of binding at x and their least margin (+inf without rows). Returns as qp2d_project. */
__attribute__((visibility("default")))
int qp2d_filter_solve(int k, const double *G, const double *b, const double *p, double tol, double norm_eps,
                      double feas_tol, double *work, double *out) {
    double *A = work, *c = work + 2 * (k + 4);
    const double sa = p[0], sw = p[1];
    int m = 0;
    for (int i = 0; i < k; ++i) {
        const double gx = G[2 * i] / sa, gy = G[2 * i + 1] / sw;
        const double n = hypot(gx, gy);
        if (!(n > norm_eps)) continue;
        A[2 * m] = gx / n; A[2 * m + 1] = gy / n; c[m] = b[i] / n;
        ++m;
    }
    const int nb = m;
    const double bounds[4][3] = {{1.0, 0.0, p[2] * sa}, {-1.0, 0.0, -p[4] * sa},
                                 {0.0, 1.0, p[3] * sw}, {0.0, -1.0, -p[5] * sw}};
    for (int i = 0; i < 4; ++i, ++m) { A[2 * m] = bounds[i][0]; A[2 * m + 1] = bounds[i][1]; c[m] = bounds[i][2]; }
    const double z0[2] = {p[6] * sa, p[7] * sw};
    double z[2];
    const int res = qp2d_project(m, A, c, z0, tol, z);
    out[4] = (double)nb;
    if (res < 0) return res;
    double xa = z[0] / sa, xw = z[1] / sw;
    xa = xa < p[2] ? p[2] : (xa > p[4] ? p[4] : xa);
    xw = xw < p[3] ? p[3] : (xw > p[5] ? p[5] : xw);
    const double za = xa * sa, zw = xw * sw;
    double min_slack = INFINITY;
    int active = 0;
    for (int i = 0; i < nb; ++i) {
        const double s = A[2 * i] * za + A[2 * i + 1] * zw - c[i];
        if (s < min_slack) min_slack = s;
        if (s <= 10.0 * feas_tol) ++active;
    }
    out[0] = xa; out[1] = xw; out[2] = (double)active; out[3] = min_slack;
    return res;
}
