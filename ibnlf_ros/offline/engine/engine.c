/* The offline closed loop in C: the iBLF step and the RK4 plant, per robot.
 *
 * Mirrors the numpy path expression by expression (same expressions, same order, so the two
 * agree to rounding; test/integration/test_c_engine.py holds them to 1e-9):
 *   axis_terms  = iblf.axis_terms on floats, with its series branch
 *   fk_jac      = RRPKinematics: forward kinematics and Jacobian
 *   accel       = RRPDynamics._accel, LDL^T with M23 = 0
 *   rk4         = integrator.rk4_hold for one arm
 *   step        = IblfController.step for one robot: the adaptation, the NN layer (the RBF,
 *                 the structured basis or the regressor with one theta), the barrier-first
 *                 allocation, the brakes, the tracking yield, the push-back
 *   structured_factors = StructuredBasis's scalar path: the per-axis Gaussians and v
 *   regressor_factors  = RegressorBasis._one (nn.basis regressor_shared): the S_i per axis
 *   ibnlf_block = samples k0 .. k0 + nsteps - 1 for every robot
 * Compiled by clib.py (beside this file) with the C compiler (-O2, no -ffast-math: IEEE
 * semantics as numpy's) and called through ctypes. Arrays are C-contiguous doubles, int64
 * and bools as one byte (numpy's bool_), in the shapes batch.prepare gives them.
 *
 * The constants of a run come as named records, each mirrored field for field by a
 * ctypes.Structure of the same name in clib.py and filled by name in batch.prepare:
 *   IblfParams  the controller's gains, limits and safety-filter constants (and the
 *               regressor's scales: it has no layout record)
 *   PlantParams the simulated arm's model, its effort clip and its integrator
 *   RbfLayout   the RBF network's centres and their factored form (nn.basis rbf)
 *   StructuredLayout the structured basis's lattice and factor scales (nn.basis structured,
 *               StructuredBasis.layout())
 * ibnlf_record_size / ibnlf_record_field export the compiler's layout of each (sizeof and
 * offsetof of every field) so that clib checks its Structures against it on load, and
 * test/integration/test_c_engine.py asserts they agree: a field added on one side only cannot go unseen.
 */

#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int64_t i64;
typedef unsigned char u8;

/* The controller (IblfController's ControllerParams and the constants of saturation). Per
 * axis [3] are task-space axes x, y, z; per joint [3] the joints 1..3. */
typedef struct {
    double kc[3];               /* constraint half-widths [m]: |x_i| < kc_i (per axis) */
    double kz[3];               /* kappa_z (13) */
    double kw[3];               /* diagonal of K_omega (17) */
    double gamma[3];            /* Gamma_i (22) */
    double sigma[3];            /* sigma_i leakage (22) */
    double sigma_p[3];          /* sigma_p,i leakage (23) */
    double delta[3];            /* tanh widths (20) */
    double effort_limit[3];     /* the controller's limit per joint [N m, N m, N] */
    double brake_zone[3];       /* saturation.brake_parameters: zone [m] (per axis) */
    double brake_stiffness[3];  /*   and wall stiffness [N/m] (per axis) */
    double brake_decel;         /*   decel [m/s^2] */
    double brake_gain;          /*   gain [N s/m] */
    double keep_r_min;          /* saturation.keep_out_parameters: r_min [m] */
    double keep_decel;          /*   decel [m/s^2] */
    double keep_gain;           /*   gain [N s/m] */
    double keep_stiffness;      /*   stiffness [N/m] */
    double keep_zone;           /* saturation.KEEP_OUT_ZONE [m] */
    double spin_speed;          /* saturation.spin_speed [rad/s] */
    double spin_gain;           /* saturation.SPIN_GAIN [N m s/rad] */
    double max_adaptation_dt;   /* the adaptation step is min(dt, this) [s] */
    double input_scale[12];     /* RBFNetwork.layout().scale: Z is scaled by it */
    i64 freeze_on_brake;        /* adaptation_freeze: 1 'brakes' (no adaptation while a brake
                                   acts, as while the limits bind), 0 'limits' */
    double max_error;           /* adaptation_max_error: no adaptation while |z| >= this [m];
                                   0: off */
    /* nn.basis regressor_shared (RegressorBasis(shared=True), ibnlf_ros/core/regressor.py):
       1 selects it (the RBF and structured records are then NULL), 0 another basis */
    i64 regressor;
    double reg_inv_acceleration; /* 1 / a_s [s^2/m] */
    double reg_inv_velocity;    /* 1 / v_s [s/m] */
    double reg_inv_friction;    /* 1 / eps_f [s/rad, s/m] */
    double reg_factor_limit;    /* clip every factor to +-this; 0: no clip */
} IblfParams;

#define REG_FACTORS 11          /* SHARED_FACTORS: S_i (11,) per axis, one theta */

/* The plant (sim_plant: RRPDynamics without the per-robot m3, and PlantConfig) */
typedef struct {
    double m2, I1, I2, l1, fv, fc, eps, g;  /* RRPDynamics */
    double dt;                  /* the plant's sample period [s]: arm.t = k dt */
    double effort_limit[3];     /* the plant clips the applied effort to this */
    i64 substeps;               /* RK4 substeps per sample */
} PlantParams;

/* The network's constant layout (RBFNetwork.layout(), and its factored form:
 * ibnlf_ros.offline.engine.batch.factor_centres) */
typedef struct {
    i64 nodes;
    const double *centres;      /* (nodes, 12) the scaled centres */
    const double *centres_sq;   /* (nodes,) their squared norms */
    const i64 *kidx;            /* (nk,) the inputs that count (input_scale != 0) */
    i64 nk;
    i64 factored;               /* 1: the product over distinct centre values per input */
    const i64 *fidx;            /* (nodes, fcols) node j's value index per input */
    i64 fcols;
    const double *fval;         /* (frows, fwidth) the distinct values per input */
    i64 fwidth;
    const i64 *fcount;          /* (nk,) how many distinct values each input has */
} RbfLayout;

/* The structured basis S = g(x) (x) v(Z, dq) of ibnlf_ros/core/structured.py (docs/derivations.md
 * (D4)), as StructuredBasis.layout() gives it: per position axis i the lattice centres and
 * 1 / (width spacing); node (a, b, c) times factor k is entry ((a n2 + b) n3 + c) factors + k
 * of S. The RRP arm: 3 joints, factors = 19. */
typedef struct {
    i64 lattice[3];             /* nodes per position axis n1, n2, n3 */
    const double *centres_x1;   /* (n1,) the centres on x1 [m] */
    const double *centres_x2;   /* (n2,) on x2 */
    const double *centres_x3;   /* (n3,) on x3 */
    double inv_width[3];        /* 1 / (lattice_width spacing) per axis [1/m]; 0: one node */
    double inv_acceleration;    /* 1 / a_s [s^2/m] */
    double inv_velocity;        /* 1 / v_s [s/m] */
    double inv_friction;        /* 1 / eps_f [s/rad, s/m] */
    double factor_limit;        /* clip every factor to +-this; 0: no clip */
    i64 n_joints;               /* n: the tanh(dq / eps_f) factors */
    i64 factors;                /* m = 16 + n */
    i64 size;                   /* l = n1 n2 n3 m */
} StructuredLayout;

/* The layout the compiler gave the records, for clib's check: record 0 IblfParams, 1
 * PlantParams, 2 RbfLayout, 3 StructuredLayout. ibnlf_record_size is its sizeof (0 for no such record);
 * ibnlf_record_field names field k and gives its offsetof and sizeof, NULL past the last. */
typedef struct {
    const char *name;
    size_t offset, size;
} FieldInfo;

#define FIELD(T, f) {#f, offsetof(T, f), sizeof(((T *)0)->f)}
static const FieldInfo PARAMS_FIELDS[] = {
    FIELD(IblfParams, kc), FIELD(IblfParams, kz), FIELD(IblfParams, kw),
    FIELD(IblfParams, gamma), FIELD(IblfParams, sigma), FIELD(IblfParams, sigma_p),
    FIELD(IblfParams, delta), FIELD(IblfParams, effort_limit), FIELD(IblfParams, brake_zone),
    FIELD(IblfParams, brake_stiffness), FIELD(IblfParams, brake_decel),
    FIELD(IblfParams, brake_gain), FIELD(IblfParams, keep_r_min), FIELD(IblfParams, keep_decel),
    FIELD(IblfParams, keep_gain), FIELD(IblfParams, keep_stiffness),
    FIELD(IblfParams, keep_zone), FIELD(IblfParams, spin_speed), FIELD(IblfParams, spin_gain),
    FIELD(IblfParams, max_adaptation_dt), FIELD(IblfParams, input_scale),
    FIELD(IblfParams, freeze_on_brake), FIELD(IblfParams, max_error),
    FIELD(IblfParams, regressor), FIELD(IblfParams, reg_inv_acceleration),
    FIELD(IblfParams, reg_inv_velocity), FIELD(IblfParams, reg_inv_friction),
    FIELD(IblfParams, reg_factor_limit), {NULL, 0, 0}};
static const FieldInfo PLANT_FIELDS[] = {
    FIELD(PlantParams, m2), FIELD(PlantParams, I1), FIELD(PlantParams, I2),
    FIELD(PlantParams, l1), FIELD(PlantParams, fv), FIELD(PlantParams, fc),
    FIELD(PlantParams, eps), FIELD(PlantParams, g), FIELD(PlantParams, dt),
    FIELD(PlantParams, effort_limit), FIELD(PlantParams, substeps), {NULL, 0, 0}};
static const FieldInfo LAYOUT_FIELDS[] = {
    FIELD(RbfLayout, nodes), FIELD(RbfLayout, centres), FIELD(RbfLayout, centres_sq),
    FIELD(RbfLayout, kidx), FIELD(RbfLayout, nk), FIELD(RbfLayout, factored),
    FIELD(RbfLayout, fidx), FIELD(RbfLayout, fcols), FIELD(RbfLayout, fval),
    FIELD(RbfLayout, fwidth), FIELD(RbfLayout, fcount), {NULL, 0, 0}};
static const FieldInfo STRUCTURED_FIELDS[] = {
    FIELD(StructuredLayout, lattice), FIELD(StructuredLayout, centres_x1),
    FIELD(StructuredLayout, centres_x2), FIELD(StructuredLayout, centres_x3),
    FIELD(StructuredLayout, inv_width), FIELD(StructuredLayout, inv_acceleration),
    FIELD(StructuredLayout, inv_velocity), FIELD(StructuredLayout, inv_friction),
    FIELD(StructuredLayout, factor_limit), FIELD(StructuredLayout, n_joints),
    FIELD(StructuredLayout, factors), FIELD(StructuredLayout, size), {NULL, 0, 0}};
#undef FIELD

static const FieldInfo *const RECORD_FIELDS[] = {PARAMS_FIELDS, PLANT_FIELDS, LAYOUT_FIELDS,
                                                 STRUCTURED_FIELDS};
static const size_t RECORD_SIZES[] = {sizeof(IblfParams), sizeof(PlantParams),
                                      sizeof(RbfLayout), sizeof(StructuredLayout)};
#define N_RECORDS ((i64)(sizeof(RECORD_SIZES) / sizeof(RECORD_SIZES[0])))

size_t ibnlf_record_size(i64 record)
{
    return record >= 0 && record < N_RECORDS ? RECORD_SIZES[record] : 0;
}

const char *ibnlf_record_field(i64 record, i64 k, size_t *offset, size_t *size)
{
    if (record < 0 || record >= N_RECORDS || k < 0)
        return NULL;
    const FieldInfo *f = RECORD_FIELDS[record];
    for (i64 j = 0; j < k; j++)
        if (f[j].name == NULL)
            return NULL;
    if (f[k].name == NULL)
        return NULL;
    *offset = f[k].offset;
    *size = f[k].size;
    return f[k].name;
}

/* Python's max/min of two floats (max(a, b) is b only when b > a) */
static inline double pmax(double a, double b) { return b > a ? b : a; }
static inline double pmin(double a, double b) { return b < a ? b : a; }

static inline double sgn(double v) { return v > 0.0 ? 1.0 : (v < 0.0 ? -1.0 : 0.0); }

/* Fault in every page of a fresh allocation (calloc maps its pages on first touch): the
 * compiled 1 kHz paths (hotpath_rt.c, plant_rt.c, which include this file) call it at
 * creation, so that no first-touch page fault lands in their thread and the RSS is there
 * from the start (docs/performance.md) */
static inline void touch_pages(void *mem, size_t size)
{
    for (size_t o = 0; o < size; o += 4096)
        ((volatile char *)mem)[o] = 0;
    if (size > 0)
        ((volatile char *)mem)[size - 1] = 0;     /* the last page, wherever it starts */
}

static inline double f_of(double u, double kc)
{
    double au = fabs(u);
    return sgn(u) * 0.5 * log1p(2.0 * au / (kc - au));
}

/* iblf.axis_terms on floats: alpha (13), its derivative, phi (18) */
static void axis_terms(double x, double dx, double xd, double dxd, double ddxd, double kc,
                       double kz, double *alpha, double *dalpha, double *phi)
{
    double z = x - xd;
    double kz_ = kc * fabs(z);
    double D;
    if (z >= 0.0)
        D = (kc - x) * (kc + xd) + kz_;
    else
        D = (kc - xd) * (kc + x) + kz_;
    double w = z * kc / D;
    double F;
    if (fabs(w) <= 0.5)
        F = atanh(w);
    else
        F = f_of(x, kc) - f_of(xd, kc);
    double L = w == 0.0 ? 1.0 : F / w;
    double T;
    if (fabs(w) < 0.03) {                      /* _series_T by Horner in w^2 */
        double w2 = w * w;
        T = 0.0 * w2;
        for (int n = 6; n >= 0; n--)
            T = T * w2 + 1.0 / (2 * n + 3);
    } else {
        T = (F - w) / (w * w * w);
    }
    double A = L * kc / D;
    double ex = (kc - x) * (kc + x);
    double exd = (kc - xd) * (kc + xd);
    double rb = ex * A / kc;
    double drb_dx = (-2.0 * x * A + (x * L - kc * w * T) * kc / D) / kc;
    double drb_dxd = ex * (xd * L + kc * w * T) / (D * exd);
    *alpha = -kz * z + dxd * rb;
    *dalpha = -kz * (dx - dxd) + ddxd * rb + dxd * (drb_dx * dx + drb_dxd * dxd);
    *phi = kc * kc * z / ((kc - x) * (kc + x));
}

static void fk_jac(const double *q, double l1, double *x, double J[3][3])
{
    double s = sin(q[1]), c = cos(q[1]);
    double s1 = sin(q[0]), c1 = cos(q[0]);
    double qs = q[2] * s;
    x[0] = q[2] * c;
    x[1] = l1 * c1 - qs * s1;
    x[2] = l1 * s1 + qs * c1;
    J[0][0] = 0.0;
    J[0][1] = -qs;
    J[0][2] = c;
    J[1][0] = -l1 * s1 - qs * c1;
    J[1][1] = -q[2] * c * s1;
    J[1][2] = -s * s1;
    J[2][0] = l1 * c1 - qs * s1;
    J[2][1] = q[2] * c * c1;
    J[2][2] = s * c1;
}

/* RRPDynamics._accel: qdd from M qdd = tau - C qd - G - F (LDL^T, M23 = 0) */
static void accel(double q1, double q2, double q3, double d1, double d2, double d3,
                  double t1, double t2, double t3, double m3, const PlantParams *pl,
                  double *out)
{
    (void)q1;
    const double m2 = pl->m2, I1 = pl->I1, I2 = pl->I2, l1 = pl->l1, fv = pl->fv,
                 fc = pl->fc, eps = pl->eps, g = pl->g;
    double s = sin(q2), c = cos(q2);
    double m11 = m3 * q3 * q3 * s * s + (m2 + m3) * l1 * l1 + I1;
    double m12 = m3 * q3 * l1 * c;
    double m13 = m3 * l1 * s;
    double m22 = m3 * q3 * q3 + I2;
    double m33 = m3;
    double h1 = m3 * ((q3 * q3 * s * c * d2 + q3 * s * s * d3) * d1
                      + (q3 * q3 * s * c * d1 - l1 * q3 * s * d2 + l1 * c * d3) * d2
                      + (q3 * s * s * d1 + l1 * c * d2) * d3);
    double h2 = m3 * (-q3 * q3 * s * c * d1 * d1 + q3 * d3 * d2 + q3 * d2 * d3);
    double h3 = m3 * (-q3 * s * s * d1 * d1 - q3 * d2 * d2);
    double r1 = t1 - h1 - (fv * d1 + fc * tanh(d1 / eps));
    double r2 = t2 - h2 + m3 * g * q3 * s - (fv * d2 + fc * tanh(d2 / eps));
    double r3 = t3 - h3 - m3 * g * c - (fv * d3 + fc * tanh(d3 / eps));
    double D1 = m11;
    double L21 = m12 / D1;
    double L31 = m13 / D1;
    double D2 = m22 - L21 * L21 * D1;
    double L32 = -L21 * L31 * D1 / D2;
    double D3 = m33 - L31 * L31 * D1 - L32 * L32 * D2;
    double y1 = r1;
    double y2 = r2 - L21 * y1;
    double y3 = r3 - L31 * y1 - L32 * y2;
    double a3 = y3 / D3;
    double a2 = y2 / D2 - L32 * a3;
    double a1 = y1 / D1 - L21 * a2 - L31 * a3;
    out[0] = a1;
    out[1] = a2;
    out[2] = a3;
}

/* integrator.rk4_hold for one arm over dt in pl->substeps steps, in place */
static void rk4(double *q, double *dq, const double *tau, double dt, double m3,
                const PlantParams *pl)
{
    const i64 substeps = pl->substeps;
    double h = dt / (double)substeps;
    double t1 = tau[0], t2 = tau[1], t3 = tau[2];
    double s[6], k[4][6], y[6], a[3];
    for (int i = 0; i < 3; i++) {
        s[i] = q[i];
        s[3 + i] = dq[i];
    }
    for (i64 sub = 0; sub < substeps; sub++) {
        for (int stage = 0; stage < 4; stage++) {
            if (stage == 0) {
                for (int i = 0; i < 6; i++)
                    y[i] = s[i];
            } else if (stage < 3) {
                for (int i = 0; i < 6; i++)
                    y[i] = s[i] + 0.5 * h * k[stage - 1][i];
            } else {
                for (int i = 0; i < 6; i++)
                    y[i] = s[i] + h * k[2][i];
            }
            accel(y[0], y[1], y[2], y[3], y[4], y[5], t1, t2, t3, m3, pl, a);
            k[stage][0] = y[3];
            k[stage][1] = y[4];
            k[stage][2] = y[5];
            k[stage][3] = a[0];
            k[stage][4] = a[1];
            k[stage][5] = a[2];
        }
        for (int i = 0; i < 6; i++)
            s[i] = s[i] + (h / 6.0) * (k[0][i] + 2.0 * k[1][i] + 2.0 * k[2][i] + k[3][i]);
    }
    for (int i = 0; i < 3; i++) {
        q[i] = s[i];
        dq[i] = s[3 + i];
    }
}

/* StructuredBasis._one up to g (x) v: the normalised Gaussians of each position axis into
 * g[0 .. n1 + n2 + n3 - 1] (axis by axis), each exp(min u^2 - u^2) / sum with u = (x_i - c)
 * inv_width_i, and the factors v (m,) = [1, dalpha / a_s, vec(dx alpha^T) / v_s^2, dx / v_s,
 * tanh(dq / eps_f)], clipped to +-factor_limit when that is > 0. */
static void structured_factors(const StructuredLayout *L, const double *Z, const double *dq,
                               double *g, double *v)
{
    const double *cs[3] = {L->centres_x1, L->centres_x2, L->centres_x3};
    double *ga = g;
    for (int i = 0; i < 3; i++) {
        i64 n = L->lattice[i];
        double k = L->inv_width[i], lo = 0.0;
        for (i64 c = 0; c < n; c++) {
            double u = (Z[i] - cs[i][c]) * k;
            ga[c] = u * u;
            if (c == 0 || ga[c] < lo)
                lo = ga[c];
        }
        double s = 0.0;
        for (i64 c = 0; c < n; c++) {
            ga[c] = exp(lo - ga[c]);
            s += ga[c];
        }
        for (i64 c = 0; c < n; c++)
            ga[c] = ga[c] / s;
        ga += n;
    }
    const double *dx = Z + 3, *al = Z + 6, *da = Z + 9;
    double ivv = L->inv_velocity * L->inv_velocity;
    i64 f = 0;
    v[f++] = 1.0;
    for (int j = 0; j < 3; j++)
        v[f++] = da[j] * L->inv_acceleration;
    for (int j = 0; j < 3; j++)
        for (int kk = 0; kk < 3; kk++)
            v[f++] = (dx[j] * al[kk]) * ivv;
    for (int j = 0; j < 3; j++)
        v[f++] = dx[j] * L->inv_velocity;
    for (i64 j = 0; j < L->n_joints; j++)
        v[f++] = tanh(dq[j] * L->inv_friction);
    if (L->factor_limit > 0.0)
        for (i64 j = 0; j < f; j++)
            v[j] = pmin(pmax(v[j], -L->factor_limit), L->factor_limit);
}

/* RegressorBasis._one (shared): the per-axis factors S_i (3 x REG_FACTORS, row-major) of
 * (R2) in docs/derivations.md, from Z = [x, dx, alpha, dalpha], the measured q, dq and the
 * Jacobian J; J^-1 by its adjugate, S = 0 where |det J| < 1e-12 (regressor.SINGULAR). */
static void regressor_factors(const IblfParams *P, const double *Z, const double *q,
                              const double *dq, double J[3][3], double l1, double *S)
{
    double a = J[0][0], b = J[0][1], c = J[0][2], d = J[1][0], e = J[1][1], f = J[1][2];
    double g = J[2][0], hh = J[2][1], k = J[2][2];
    double A = e * k - f * hh, B = f * g - d * k, C = d * hh - e * g;
    double det = a * A + b * B + c * C;
    if (!(fabs(det) >= 1e-12)) {
        for (int j = 0; j < 3 * REG_FACTORS; j++)
            S[j] = 0.0;
        return;
    }
    double r = 1.0 / det;
    double inv[3][3] = {{A * r, (c * hh - b * k) * r, (b * f - c * e) * r},
                        {B * r, (a * k - c * g) * r, (c * d - a * f) * r},
                        {C * r, (b * g - a * hh) * r, (a * e - b * d) * r}};
    const double *al = Z + 6, *da = Z + 9;
    double dqr[3], rhs[3], ddqr[3], Jd[3][3];
    for (int m = 0; m < 3; m++)
        dqr[m] = inv[m][0] * al[0] + inv[m][1] * al[1] + inv[m][2] * al[2];
    /* rrp_jacobian_dot */
    double s = sin(q[1]), co = cos(q[1]), s1 = sin(q[0]), c1 = cos(q[0]), q3 = q[2];
    double d1 = dq[0], d2 = dq[1], d3 = dq[2];
    Jd[0][0] = 0.0;
    Jd[0][1] = -d3 * s - q3 * co * d2;
    Jd[0][2] = -s * d2;
    Jd[1][0] = -l1 * c1 * d1 - d3 * s * c1 - q3 * co * c1 * d2 + q3 * s * s1 * d1;
    Jd[1][1] = -d3 * co * s1 + q3 * s * s1 * d2 - q3 * co * c1 * d1;
    Jd[1][2] = -co * s1 * d2 - s * c1 * d1;
    Jd[2][0] = -l1 * s1 * d1 - d3 * s * s1 - q3 * co * s1 * d2 - q3 * s * c1 * d1;
    Jd[2][1] = d3 * co * c1 - q3 * s * c1 * d2 - q3 * co * s1 * d1;
    Jd[2][2] = co * c1 * d2 - s * s1 * d1;
    for (int m = 0; m < 3; m++)
        rhs[m] = da[m] - (Jd[m][0] * dqr[0] + Jd[m][1] * dqr[1] + Jd[m][2] * dqr[2]);
    for (int m = 0; m < 3; m++)
        ddqr[m] = inv[m][0] * rhs[0] + inv[m][1] * rhs[1] + inv[m][2] * rhs[2];
    double ia = P->reg_inv_acceleration, iv = P->reg_inv_velocity, ifr = P->reg_inv_friction;
    double th[3] = {tanh(dq[0] * ifr), tanh(dq[1] * ifr), tanh(dq[2] * ifr)};
    for (int i = 0; i < 3; i++) {
        double *Si = S + i * REG_FACTORS;
        double jit[3] = {inv[0][i], inv[1][i], inv[2][i]};      /* row i of J^-T */
        int f_ = 0;
        Si[f_++] = da[i] * ia;
        Si[f_++] = i == 0 ? 1.0 : 0.0;
        for (int m = 0; m < 3; m++)
            Si[f_++] = jit[m] * ddqr[m] * ia;
        for (int m = 0; m < 3; m++)
            Si[f_++] = jit[m] * dq[m] * iv;
        for (int m = 0; m < 3; m++)
            Si[f_++] = jit[m] * th[m];
        if (P->reg_factor_limit > 0.0)
            for (int j = 0; j < REG_FACTORS; j++)
                Si[j] = pmin(pmax(Si[j], -P->reg_factor_limit), P->reg_factor_limit);
    }
}

/* One entry j of the NN layer with its value sj: the Euler step of (22) on W[.][j] (with S[j]
 * still the previous sample's S), then |W|^2 and W^T S accumulated and S[j] = sj; the same
 * operations in the same order for either basis. */
static inline void nn_entry(i64 j, double sj, int upd, const double *fw, const double *ho,
                            double *W0, double *W1, double *W2, double *S, double *acc,
                            double *ws)
{
    double w0 = W0[j], w1 = W1[j], w2 = W2[j];
    if (upd) {
        w0 = w0 * fw[0];
        w0 = w0 - ho[0] * S[j];
        w1 = w1 * fw[1];
        w1 = w1 - ho[1] * S[j];
        w2 = w2 * fw[2];
        w2 = w2 - ho[2] * S[j];
        W0[j] = w0;
        W1[j] = w1;
        W2[j] = w2;
    }
    acc[0] += w0 * w0;
    acc[1] += w1 * w1;
    acc[2] += w2 * w2;
    S[j] = sj;
    ws[0] += w0 * sj;
    ws[1] += w1 * sj;
    ws[2] += w2 * sj;
}

/* The per-robot outputs of one step (xo, zo, omo, txo, mo, so of _block, and wn) */
typedef struct {
    double x[3], z[3], om[3], tx[3], margin[3], shortfall[3], wn[3];
} StepOut;

/* IblfController.step for robot i (batch semantics) with the controller P, the NN (the
 * regressor when P->regressor, net and lat then NULL; else the structured basis lat, or when
 * lat is NULL the RBF network net; same[j]: RBF node j's centre indices are node j-1's) and
 * the arm's l1. S is robot i's previous S (RBF; the regressor's three S_i, 3 x 11) or the
 * factors it is rebuilt from (structured). E is the scratch of the RBF or structured layer.
 * flags: saturated, violation, limited (the nominal command J^T tau_x exceeds a limit:
 * tau_unsaturated of the numpy path). */
static void step(i64 i, const double *qm, const double *dqm, const double *xd,
                 const double *dxd, const double *ddxd, double h, double *Wi, double *p_hat,
                 double *S, double *om_prev, double *dp_prev, u8 *active, const IblfParams *P,
                 const RbfLayout *net, const StructuredLayout *lat, const u8 *same, double l1,
                 double *tau, StepOut *o, double *E, int *flags)
{
    const double *kc = P->kc, *lim = P->effort_limit;
    const i64 nodes = P->regressor ? REG_FACTORS : lat != NULL ? lat->size : net->nodes;
    double *ph = p_hat + 3 * i, *omp = om_prev + 3 * i, *dpp = dp_prev + 3 * i;
    double *wn = o->wn;
    /* forward Euler of (22)-(23) with the previous derivative. The weights are updated in
       the same pass over the nodes that evaluates the new S and W^T S (one pass instead of
       _step's two); every element and every sum sees the same operations in the same
       order as there, so the results are the same to the bit (the regressor's: to rounding,
       numpy sums its S_i with BLAS dots and einsum). */
    int upd = h > 0.0 && active[i];
    double fw[3] = {1.0, 1.0, 1.0}, ho[3] = {0.0, 0.0, 0.0}, hgs[3] = {0.0, 0.0, 0.0};
    if (upd) {
        for (int a = 0; a < 3; a++) {
            double hg = h * P->gamma[a];
            hgs[a] = hg;
            fw[a] = 1.0 - hg * P->sigma[a];
            ho[a] = hg * omp[a];
            ph[a] = pmax(ph[a] + h * dpp[a], 0.0);
        }
    }
    double x[3], dx[3], J[3][3];
    fk_jac(qm, l1, x, J);
    int viol = 0;
    for (int a = 0; a < 3; a++) {
        dx[a] = J[a][0] * dqm[0] + J[a][1] * dqm[1] + J[a][2] * dqm[2];
        o->margin[a] = 1.0 - fabs(x[a]) / kc[a];
        if (o->margin[a] <= 0.0)
            viol = 1;
    }
    double alpha[3], dal[3], phi[3], om[3];
    for (int a = 0; a < 3; a++) {
        double xs = o->margin[a] <= 0.0 ? 0.0 : x[a];
        axis_terms(xs, dx[a], xd[a], dxd[a], ddxd[a], kc[a], P->kz[a], &alpha[a], &dal[a],
                   &phi[a]);
        o->z[a] = x[a] - xd[a];
        om[a] = dx[a] - alpha[a];
    }
    /* S(Z), Z = [x, dx, alpha, dalpha]: |zk|^2 - 2 zk.ck + |ck|^2 as RBFNetwork */
    double Z[12], zk[12];
    for (int a = 0; a < 3; a++) {
        Z[a] = x[a];
        Z[3 + a] = dx[a];
        Z[6 + a] = alpha[a];
        Z[9 + a] = dal[a];
    }
    double acc[3] = {0.0, 0.0, 0.0}, ws[3] = {0.0, 0.0, 0.0};
    double *W0 = Wi, *W1 = Wi + nodes, *W2 = Wi + 2 * nodes;
    if (P->regressor) {
        /* regressor_shared: one theta (the rows of W equal), (R3): W_a = W_a (1 - h Gamma_a
           sigma_a) - h Gamma_a sum_j omega_j S_j with the previous sample's S (in S, 3 x
           REG_FACTORS), then the new S_a and W_a^T S_a per axis */
        double Sn[3 * REG_FACTORS];
        regressor_factors(P, Z, qm, dqm, J, l1, Sn);
        double *Wr[3] = {W0, W1, W2};
        for (i64 j = 0; j < REG_FACTORS; j++) {
            double gj = upd ? (omp[0] * S[j] + omp[1] * S[REG_FACTORS + j])
                              + omp[2] * S[2 * REG_FACTORS + j] : 0.0;
            for (int a = 0; a < 3; a++) {
                double w = Wr[a][j];
                if (upd) {
                    w = w * fw[a];
                    w = w - hgs[a] * gj;
                    Wr[a][j] = w;
                }
                acc[a] += w * w;
                ws[a] += w * Sn[a * REG_FACTORS + j];
            }
        }
        memcpy(S, Sn, sizeof Sn);
    } else if (lat != NULL) {
        /* S = g (x) v: node (a, b, c) is (g1_a g2_b) g3_c, entry j = node m + k is it times
           v_k. S is never stored: S holds the factors g1, g2, g3, v of the previous sample,
           from which its entries are rebuilt by the same products (so bit for bit the S the
           numpy path keeps); the sums over one node's m entries are taken first, then added
           (a different order from numpy's BLAS dots, equal to rounding). */
        const i64 n1 = lat->lattice[0], n2 = lat->lattice[1], n3 = lat->lattice[2];
        const i64 m = lat->factors, nf = n1 + n2 + n3 + m;
        double *g1 = E, *g2 = E + n1, *g3 = E + n1 + n2, *v = E + n1 + n2 + n3;
        const double *p1 = S, *p2 = S + n1, *p3 = S + n1 + n2, *pv = S + n1 + n2 + n3;
        structured_factors(lat, Z, dqm, E, v);
        i64 j = 0;
        for (i64 a = 0; a < n1; a++)
            for (i64 b = 0; b < n2; b++) {
                double gab = g1[a] * g2[b], pab = p1[a] * p2[b];
                for (i64 c = 0; c < n3; c++, j += m) {
                    double gp = gab * g3[c], pp = pab * p3[c];
                    double a0 = 0.0, a1 = 0.0, a2 = 0.0, s0 = 0.0, s1 = 0.0, s2 = 0.0;
                    double *w0p = W0 + j, *w1p = W1 + j, *w2p = W2 + j;
                    for (i64 k = 0; k < m; k++) {
                        double sj = gp * v[k];
                        double w0 = w0p[k], w1 = w1p[k], w2 = w2p[k];
                        if (upd) {
                            double sp = pp * pv[k];
                            w0 = w0 * fw[0];
                            w0 = w0 - ho[0] * sp;
                            w1 = w1 * fw[1];
                            w1 = w1 - ho[1] * sp;
                            w2 = w2 * fw[2];
                            w2 = w2 - ho[2] * sp;
                            w0p[k] = w0;
                            w1p[k] = w1;
                            w2p[k] = w2;
                        }
                        a0 += w0 * w0;
                        a1 += w1 * w1;
                        a2 += w2 * w2;
                        s0 += w0 * sj;
                        s1 += w1 * sj;
                        s2 += w2 * sj;
                    }
                    acc[0] += a0;
                    acc[1] += a1;
                    acc[2] += a2;
                    ws[0] += s0;
                    ws[1] += s1;
                    ws[2] += s2;
                }
            }
        memcpy(S, E, sizeof(double) * (size_t)nf);      /* this sample's factors, for (22) */
    } else {
        double zz = 0.0;
        for (int m = 0; m < 12; m++) {
            zk[m] = Z[m] * P->input_scale[m];
            zz += zk[m] * zk[m];
        }
        if (net->factored) {
            /* exp(-sum_m u_m^2) = prod_m exp(-u_m^2): one exp per distinct centre value */
            for (i64 mm = 0; mm < net->nk; mm++) {
                i64 m = net->kidx[mm];
                for (i64 v = 0; v < net->fcount[mm]; v++) {
                    double u = zk[m] - net->fval[mm * net->fwidth + v];
                    E[mm * net->fwidth + v] = exp(-(u * u));
                }
            }
        }
        double sj = 1.0;
        for (i64 j = 0; j < nodes; j++) {
            if (net->factored) {
                /* a node whose centre repeats the previous node's has its product, bit for
                   bit (the literal layout: one product for all nodes) */
                if (j == 0 || !same[j]) {
                    const i64 *fj = net->fidx + j * net->fcols;
                    sj = 1.0;
                    for (i64 mm = 0; mm < net->nk; mm++)
                        sj *= E[mm * net->fwidth + fj[mm]];
                }
            } else {
                double dot = 0.0;
                const double *ckj = net->centres + j * 12;
                for (i64 mm = 0; mm < net->nk; mm++) {
                    i64 m = net->kidx[mm];
                    dot += zk[m] * ckj[m];
                }
                double d2 = zz - 2.0 * dot + net->centres_sq[j];
                sj = exp(-pmax(d2, 0.0));
            }
            nn_entry(j, sj, upd, fw, ho, W0, W1, W2, S, acc, ws);
        }
    }
    wn[0] = sqrt(acc[0]);
    wn[1] = sqrt(acc[1]);
    wn[2] = sqrt(acc[2]);
    double *tx = o->tx;
    double tw[3];
    for (int a = 0; a < 3; a++) {
        tw[a] = tanh(om[a] / P->delta[a]);
        tx[a] = -P->kw[a] * om[a] - phi[a] + ws[a] - ph[a] * tw[a];
    }
    double raw[3];
    int over = 0;
    for (int j = 0; j < 3; j++) {
        raw[j] = tx[0] * J[0][j] + tx[1] * J[1][j] + tx[2] * J[2][j];
        if (fabs(raw[j]) > lim[j])
            over = 1;
    }
    int limited = over;                 /* the nominal command exceeds a limit */
    /* the safety filter: brake, keep-out wall, spin brake */
    double decel = P->brake_decel, gain = P->brake_gain;
    double brake[3], boxb[3];
    int braking = 0;
    for (int a = 0; a < 3; a++) {
        double s_ = sgn(x[a]);
        double v = s_ * dx[a];
        double hh = kc[a] - fabs(x[a]);
        double push = gain * pmax(v - sqrt(2.0 * decel * pmax(hh, 0.0)), 0.0);
        push = push + P->brake_stiffness[a] * pmax(P->brake_zone[a] - hh, 0.0);
        brake[a] = -s_ * push;
        boxb[a] = brake[a];
    }
    double r = sqrt(x[1] * x[1] + x[2] * x[2]);
    double sr = r > 0.0 ? r : 1.0;
    double n1 = x[1] / sr, n2 = x[2] / sr;
    double hr = r - P->keep_r_min;
    double vr = -(n1 * dx[1] + n2 * dx[2]);
    double pr = (P->keep_gain * pmax(vr - sqrt(2.0 * P->keep_decel * pmax(hr, 0.0)), 0.0)
                 + P->keep_stiffness * pmax(P->keep_zone - hr, 0.0));
    brake[1] = brake[1] + n1 * pr;
    brake[2] = brake[2] + n2 * pr;
    double spin[3];
    for (int j = 0; j < 3; j++) {
        if (j < 2) {
            double ex_ = pmax(fabs(dqm[j]) - P->spin_speed, 0.0);
            spin[j] = -sgn(dqm[j]) * P->spin_gain * ex_;
        } else {
            spin[j] = 0.0;
        }
        if (brake[j] != 0.0 || spin[j] != 0.0)
            braking = 1;
    }
    int pick = over || braking;
    for (int j = 0; j < 3; j++)
        o->shortfall[j] = 0.0;
    if (pick || viol) {
        double ts[3], tt[3], ft[3];
        /* saturation.yield_to_safety: tracking does not push against an acting barrier */
        for (int a = 0; a < 3; a++) {
            double fa = tx[a] + phi[a];
            ft[a] = (boxb[a] != 0.0 && boxb[a] * fa < 0.0) ? 0.0 : fa;
        }
        if (pr > 0.0 && r > 0.0) {
            double c_ = n1 * ft[1] + n2 * ft[2];
            if (c_ < 0.0) {
                ft[1] = ft[1] - c_ * n1;
                ft[2] = ft[2] - c_ * n2;
            }
        }
        for (int j = 0; j < 3; j++) {
            ts[j] = ((brake[0] - phi[0]) * J[0][j] + (brake[1] - phi[1]) * J[1][j]
                     + (brake[2] - phi[2]) * J[2][j]) + spin[j];
            tt[j] = ft[0] * J[0][j] + ft[1] * J[1][j] + ft[2] * J[2][j];
        }
        /* saturation.allocate */
        double sigma_ = 1.0;
        for (int j = 0; j < 3; j++) {
            double sf = pmax(fabs(ts[j]) - lim[j], 0.0);
            o->shortfall[j] = sf;
            double tsc = pmin(pmax(ts[j], -lim[j]), lim[j]);
            double room = tt[j] >= 0.0 ? lim[j] - tsc : lim[j] + tsc;
            double aa = fabs(tt[j]);
            if (aa > room && !(sf > 0.0))
                sigma_ = pmin(sigma_, room / (aa > 0.0 ? aa : 1.0));
        }
        sigma_ = pmin(pmax(sigma_, 0.0), 1.0);
        if (pick) {
            for (int j = 0; j < 3; j++) {
                double tsc = pmin(pmax(ts[j], -lim[j]), lim[j]);
                double tj = o->shortfall[j] > 0.0 ? tsc : tsc + sigma_ * tt[j];
                raw[j] = pmin(pmax(tj, -lim[j]), lim[j]);
            }
        }
        if (sigma_ < 1.0)
            over = 1;
        if (viol) {
            /* saturation.push_back, and tau_x = -sign(x_i) on the violated axes */
            double p0[3];
            for (int a = 0; a < 3; a++)
                p0[a] = pmin(pmax(x[a], -kc[a]), kc[a]) - x[a];
            double big = 0.0;
            for (int j = 0; j < 3; j++) {
                raw[j] = p0[0] * J[0][j] + p0[1] * J[1][j] + p0[2] * J[2][j];
                big = pmax(big, fabs(raw[j]));
            }
            double den = big > 0.0 ? 0.05 * big : 1.0;
            for (int j = 0; j < 3; j++)
                raw[j] = pmin(pmax(raw[j] / den, -1.0), 1.0) * lim[j];
            for (int a = 0; a < 3; a++)
                tx[a] = o->margin[a] <= 0.0 ? -sgn(x[a]) : 0.0;
        }
    }
    for (int j = 0; j < 3; j++)
        tau[j] = pmin(pmax(raw[j], -lim[j]), lim[j]);
    int far = P->max_error > 0.0
              && sqrt(o->z[0] * o->z[0] + o->z[1] * o->z[1] + o->z[2] * o->z[2])
                 >= P->max_error;
    active[i] = !(over || viol || (P->freeze_on_brake && braking) || far);
    for (int a = 0; a < 3; a++) {
        omp[a] = om[a];
        dpp[a] = om[a] * tw[a] - P->sigma_p[a] * ph[a];
        o->x[a] = x[a];
        o->om[a] = om[a];
    }
    flags[0] = over;
    flags[1] = viol;
    flags[2] = limited;
}

/* _block: samples k0 .. k0 + nsteps - 1 for every robot; status[i] = k + 1 where robot i
 * diverged. The controller P, the NN (the regressor when P->regressor, net and lat NULL; else
 * the structured basis lat, or when lat is NULL the RBF network net; net may be NULL with
 * lat) and the plant pl are the records above; m3s (n,) is each robot's payload mass m3.
 * Shapes: q, dq, tau, p_hat, om_prev, dp_prev (n, 3); W (n, 3, l), l = lat->size,
 * net->nodes or REG_FACTORS; S_prev (n, l) the previous S (RBF), (n, 3 l) (the regressor),
 * or (n, n1 + n2 + n3 + factors) its factors (structured); refs (steps + 1, 3, 3); noise_q,
 * noise_v (nsteps, n, 3); dist (n, 3), t_on, t_off (n,); sums (2, n, 3); peaks (6, n, 3);
 * counts (2, n); rec (12, rec_k, n, 3); rec_flags (2, rec_k, n); track_out (2, steps + 1, 3).
 * Runs robots i0 .. i1 - 1; returns -1 when out of memory. */
int ibnlf_block(i64 k0, i64 nsteps, i64 steps, i64 dt_ns, i64 n, double *q, double *dq,
                double *tau, double *W, double *p_hat, double *S_prev, double *om_prev,
                double *dp_prev, u8 *active, const double *m3s, const IblfParams *P,
                const RbfLayout *net, const StructuredLayout *lat, const PlantParams *pl,
                const double *refs,
                const double *noise_q, const double *noise_v, const double *dist,
                const double *t_on, const double *t_off, double dist_start, double late_from,
                double *sums, double *peaks, i64 *counts, double *rec, u8 *rec_flags,
                i64 rec_k, i64 record, i64 track, double *track_out, i64 *status, i64 i0,
                i64 i1)
{
    const int reg = P->regressor != 0;
    const int rbf = !reg && lat == NULL;
    const i64 nodes = reg ? REG_FACTORS : rbf ? net->nodes : lat->size;
    const i64 sstride = reg ? 3 * REG_FACTORS : rbf ? nodes
                        : lat->lattice[0] + lat->lattice[1] + lat->lattice[2]
                          + lat->factors;        /* S_prev's row */
    const i64 nk = rbf ? net->nk : 0, fcols = rbf ? net->fcols : 0;
    const i64 fwidth = rbf ? net->fwidth : 0;
    const i64 *fidx = rbf ? net->fidx : NULL;
    double dt = dt_ns * 1e-9;
    double dtf = pl->dt;                    /* the plant's dt: arm.t = k dt */
    const double *kc = P->kc;
    /* the layer's scratch, private to this call (callers run robot ranges i0 .. i1 - 1 in
       parallel threads): the factored RBF layer's exponentials, or the structured basis's
       per-axis Gaussians and factors */
    i64 frows = nk > 0 ? nk : 1;
    i64 scratch = reg ? 1 : rbf ? frows * (fwidth > 0 ? fwidth : 1)
                      : lat->lattice[0] + lat->lattice[1] + lat->lattice[2] + lat->factors;
    double *E = malloc(sizeof(double) * (size_t)scratch);
    u8 *same = malloc((size_t)(nodes > 0 ? nodes : 1));
    if (E == NULL || same == NULL) {
        free(E);
        free(same);
        return -1;
    }
    for (i64 j = 0; j < nodes; j++)
        same[j] = j > 0 && rbf && net->factored
                  && memcmp(fidx + j * fcols, fidx + (j - 1) * fcols,
                            sizeof(i64) * (size_t)fcols) == 0;
    for (i64 i = i0; i < i1; i++) {
        if (status[i] != 0)
            continue;
        double qm[3], dqm[3], xt[3], Jt[3][3], ti[3];
        StepOut o;
        int flags[3];
        double *qi = q + 3 * i, *dqi = dq + 3 * i, *taui = tau + 3 * i;
        for (i64 kk = 0; kk < nsteps; kk++) {
            i64 k = k0 + kk;
            double t = (double)(k * dt_ns) * 1e-9;
            for (int a = 0; a < 3; a++) {
                qm[a] = qi[a] + noise_q[(kk * n + i) * 3 + a];
                dqm[a] = dqi[a] + noise_v[(kk * n + i) * 3 + a];
            }
            double h = 0.0;
            if (k > 0)
                h = pmin(dt, P->max_adaptation_dt);
            const double *rk = refs + k * 9;
            step(i, qm, dqm, rk, rk + 3, rk + 6, h, W + i * 3 * nodes, p_hat,
                 S_prev + i * sstride, om_prev, dp_prev, active, P, net, lat, same, pl->l1, taui,
                 &o, E, flags);
            /* summary: the true position at t_k */
            fk_jac(qi, pl->l1, xt, Jt);
            int anyv = 0;
            double nz2 = 0.0, nt2 = 0.0;
            for (int a = 0; a < 3; a++) {
                i64 ia = i * 3 + a;
                double rr = fabs(xt[a]) / kc[a];
                if (rr >= 1.0)
                    anyv = 1;
                peaks[0 * n * 3 + ia] = pmax(peaks[0 * n * 3 + ia], rr);
                peaks[1 * n * 3 + ia] = pmax(peaks[1 * n * 3 + ia], fabs(taui[a]));
                peaks[2 * n * 3 + ia] = pmax(peaks[2 * n * 3 + ia], o.shortfall[a]);
                peaks[3 * n * 3 + ia] = pmax(peaks[3 * n * 3 + ia], o.wn[a]);
                if (t >= late_from)
                    sums[ia] += o.z[a] * o.z[a];
                nz2 += o.z[a] * o.z[a];
                nt2 += taui[a] * taui[a];
            }
            if (anyv)
                counts[i] += 1;
            if (flags[2])
                counts[n + i] += 1;
            sums[n * 3 + i * 3 + 0] += nz2;
            peaks[4 * n * 3 + i * 3] = pmax(peaks[4 * n * 3 + i * 3], sqrt(nz2));
            sums[n * 3 + i * 3 + 1] += nt2;
            if (record) {
                const double *src[12];
                src[0] = o.x;
                src[1] = rk;
                src[2] = o.z;
                src[3] = o.om;
                src[4] = taui;
                src[5] = o.tx;
                src[6] = o.wn;
                src[7] = p_hat + 3 * i;
                src[8] = o.margin;
                src[9] = qm;
                src[10] = dqm;
                src[11] = o.shortfall;
                for (int r = 0; r < 12; r++) {
                    double *dst = rec + ((r * rec_k + k) * n + i) * 3;
                    dst[0] = src[r][0];
                    dst[1] = src[r][1];
                    dst[2] = src[r][2];
                }
                rec_flags[(0 * rec_k + k) * n + i] = (u8)flags[1];
                rec_flags[(1 * rec_k + k) * n + i] = (u8)flags[0];
            }
            if (i == track) {
                for (int a = 0; a < 3; a++) {
                    track_out[k * 3 + a] = xt[a];
                    track_out[(steps + 1) * 3 + k * 3 + a] = rk[a];
                }
            }
            if (k < steps) {
                for (int a = 0; a < 3; a++) {
                    ti[a] = pmin(pmax(taui[a], -pl->effort_limit[a]), pl->effort_limit[a]);
                    if ((double)k * dtf >= dist_start && t >= t_on[i] && t < t_off[i])
                        ti[a] = ti[a] + dist[i * 3 + a];
                }
                rk4(qi, dqi, ti, dt, m3s[i], pl);
                int bad = 0;
                for (int a = 0; a < 3; a++)
                    if (!(fabs(qi[a]) <= 1e3 && fabs(dqi[a]) <= 1e4))
                        bad = 1;
                if (bad) {
                    status[i] = k + 1;
                    break;
                }
            }
        }
    }
    free(E);
    free(same);
    return 0;
}

/* ---- one robot, one sample: the controller node's compiled hot path ------------------------
 * ibnlf_step_one = IblfController.step for one robot (batch 1) through the same `step` as
 * _block, plus what the node's diagnostics and Supervisor.after_step read. The adaptive state
 * is the caller's: W (3, l), p_hat (3,), S_prev (l,), (3 l,) (regressor) or the structured
 * factors, om_prev, dp_prev (3,), active (1,); same (l,) and E (the layer's scratch) as in
 * _block. frozen: no adaptation step, and none pending after (IblfController.frozen). dt: the
 * measured interval
 * (<= 0: no adaptation step; above max_adaptation_dt: capped). Returns 0, or 1 when x_ref
 * leaves the box |x_d,i| < kc_i (IblfController's ReferenceError_; nothing changed), or 2 for
 * a non-finite or implausible input (|v| >= 1e6; _check_plausible); both leave the state as
 * it was. */
typedef struct {
    double x[3], z[3], omega[3], tau_x[3], tau_unsaturated[3], weight_norms[3], p_hat[3];
    double barrier_margin[3], shortfall[3];
    double adapted_dt;
    i64 saturated, violation, dt_capped;
} OneStep;

int ibnlf_step_one(const double *q, const double *dq, const double *xd, const double *dxd,
                   const double *ddxd, double dt, i64 frozen, double *W, double *p_hat,
                   double *S_prev, double *om_prev, double *dp_prev, u8 *active,
                   const IblfParams *P, const RbfLayout *net, const StructuredLayout *lat,
                   const u8 *same, double l1, double *E, double *tau, OneStep *out)
{
    const double *in[5] = {q, dq, xd, dxd, ddxd};
    for (int r = 0; r < 5; r++)
        for (int a = 0; a < 3; a++)
            if (!(fabs(in[r][a]) < 1e6))
                return 2;
    if (!isfinite(dt))
        return 2;
    for (int a = 0; a < 3; a++)
        if (fabs(xd[a]) >= P->kc[a])
            return 1;
    double h = dt > 0.0 && !frozen ? pmin(dt, P->max_adaptation_dt) : 0.0;
    StepOut o;
    int flags[3];
    step(0, q, dq, xd, dxd, ddxd, h, W, p_hat, S_prev, om_prev, dp_prev, active, P, net, lat,
         same, l1, tau, &o, E, flags);
    if (frozen)
        active[0] = 0;
    double x[3], J[3][3];
    fk_jac(q, l1, x, J);
    for (int a = 0; a < 3; a++) {
        out->x[a] = o.x[a];
        out->z[a] = o.z[a];
        out->omega[a] = o.om[a];
        out->tau_x[a] = o.tx[a];
        out->weight_norms[a] = o.wn[a];
        out->p_hat[a] = p_hat[a];
        out->barrier_margin[a] = o.margin[a];
        out->shortfall[a] = o.shortfall[a];
    }
    /* the nominal J^T tau_x (tau_unsaturated) while no bound is violated (Supervisor.after_step
       reads it only then); on a violation tau_x is the push-back direction, and so is this */
    for (int j = 0; j < 3; j++)
        out->tau_unsaturated[j] = o.tx[0] * J[0][j] + o.tx[1] * J[1][j] + o.tx[2] * J[2][j];
    out->adapted_dt = h;
    out->saturated = flags[0];
    out->violation = flags[1];
    out->dt_capped = dt > P->max_adaptation_dt;
    return 0;
}
