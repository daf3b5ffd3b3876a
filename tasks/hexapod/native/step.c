/* The hexapod's time step in C: TorchHexapodSimulator's step (tasks/hexapod/torch_sim.py)
 * for one controller at a time, in double precision.
 *
 * Same model and algorithm as the torch code, in the same order: servo command; dynamics of
 * the 24-DoF tree by blocks (base 6 x 6, per leg 6 x 3 and 3 x 3; g - C v); unconstrained
 * step by the Schur complement on the base; one row per joint (servo row, or one-sided
 * velocity-limit row when the unconstrained velocity is past the limit); a contact per
 * penetrating foot sphere; active-set passes on the joint rows (the first with every joint
 * held, as one rigid body; further passes while the set changes, at most `passes` in all),
 * each with `iterations` projected Gauss-Seidel sweeps over the contacts warm-started from
 * the previous step's impulses; the last pass's projection and speed guard; integration
 * (r += v dt, R <- exp(w dt) R, q += qd dt).
 *
 * What differs from the torch code changes the result by rounding only: the small inverses
 * are closed forms (3 x 3 adjugate) and Gauss-Jordan with partial pivoting (6 x 6) instead of
 * the torch step's cofactor and block inverses; principal pivoting solves its free rows by
 * Cholesky instead of an LU solve of the whole masked system, and the frictionless problem
 * with its friction rows fixed at zero instead of without them; the contact problem is built
 * and swept on the rows of the feet on the floor only (the torch code carries the other rows
 * with zero impulse and a zero inverse diagonal, which leaves them at zero and adds nothing to
 * the others); terms that are exactly zero (links a joint does not move, legs whose joints are
 * all held in a later pass) are skipped instead of added. The servo rows' impulse bound arrives as an option (O_SERVO_BOUND, effort x dt),
 * computed in Python.
 *
 * Every model figure comes from the constants array `c` (layout C_* below, filled by
 * tasks/hexapod/native_sim.py from HexapodModel); nothing about the robot is written here.
 * Only <math.h>, <string.h> and <stdint.h>; no global state, so calls on disjoint
 * controllers may run on several threads at once.
 */

#include <math.h>
#include <stdint.h>
#include <string.h>

#define LEGS 6
#define NJ 18                 /* joints */
#define NV 24                 /* DoF: base angular, base linear, joints */
#define STATE 72              /* per controller: R (9, row-major), r (3), q (18), v (24), lam (18) */
#define PI_D 3.14159265358979323846

/* Layout of the constants array. */
#define C_MASSES 0            /* [leg][link] */
#define C_COMS 18             /* [leg][link][3], link frame */
#define C_INERTIAS 72         /* [leg][link][3][3], about the CoM, link axes */
#define C_TRUNK_INERTIA 234   /* [3][3] */
#define C_HIP_XY 243          /* [leg][2] */
#define C_HIP_YAW 255         /* [leg] */
#define C_HIP_LENGTH 261
#define C_FEMUR_LENGTH 262
#define C_FOOT_OFFSET 263     /* [3], tibia frame */
#define C_FOOT_RADIUS 266
#define C_TRUNK_MASS 267
#define C_LEG_MASS 268        /* sum of the leg links' masses */
#define C_VELOCITY_LIMIT 269
#define C_EFFORT_LIMIT 270   /* (the step uses O_SERVO_BOUND) */
#define C_GRAVITY 271
#define C_SPEED_GUARD 272
#define C_SIZE 273

/* Layout of the options array. */
#define O_DT 0
#define O_FRICTION 1
#define O_ERP 2
#define O_MAX_ERV 3
#define O_START_HEIGHT 4
#define O_SERVO_BOUND 5       /* servo rows' impulse bound: effort limit x dt */
#define O_FRICTION_RULE 6     /* 0: Coulomb (mu x the solution's normal), 1: DART's (mu x the frictionless normal) */
#define O_RELAXATION 7        /* over-relaxation factor of the Gauss-Seidel sweeps (1: plain) */
#define O_PIVOTS 8            /* most linear solves of principal pivoting after the sweeps (0: off) */
#define O_SIZE 9

#define CFM 1e-5              /* tasks/hexapod/pivoting.py: CFM, TOLERANCE */
#define TOLERANCE 1e-10

typedef struct {
    double dt, friction, erp, max_erv, servo_bound, relaxation;
    int64_t iterations, passes, velocity_limit_rows, dart_friction, pivots;
} Options;

typedef struct {
    double m_bb[6][6];
    double m_bq[LEGS][6][3];
    double m_qq[LEGS][3][3];
    double g_b[6];
    double g_q[LEGS][3];
    double jc_base[LEGS][3][6];   /* contact Jacobian rows world x, y, z: base part */
    double jc_leg[LEGS][3][3];    /* and the leg's joints */
    double height[LEGS];          /* foot sphere centre heights */
} Dynamics;

/* ---- small helpers -------------------------------------------------------------------- */

static void cross3(const double a[3], const double b[3], double out[3])
{
    double x = a[1] * b[2] - a[2] * b[1];
    double y = a[2] * b[0] - a[0] * b[2];
    double z = a[0] * b[1] - a[1] * b[0];
    out[0] = x; out[1] = y; out[2] = z;
}

static double dot3(const double a[3], const double b[3])
{
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

static void matvec3(const double m[3][3], const double x[3], double out[3])
{
    double r[3];
    for (int i = 0; i < 3; i++)
        r[i] = m[i][0] * x[0] + m[i][1] * x[1] + m[i][2] * x[2];
    memcpy(out, r, sizeof r);
}

static void matmul3(const double a[3][3], const double b[3][3], double out[3][3])
{
    double r[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            r[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
    memcpy(out, r, sizeof r);
}

/* Velocity v and velocity-product acceleration a of point p of a link whose origin o moves
 * with (vo, ao) and which turns with (w, alpha): v = vo + w x (p - o),
 * a = ao + alpha x (p - o) + w x (v - vo). */
static void point_motion(const double w[3], const double alpha[3], const double vo[3], const double ao[3],
                         const double p[3], const double o[3], double v[3], double a[3])
{
    double d[3], t1[3], t2[3], t3[3];
    for (int i = 0; i < 3; i++)
        d[i] = p[i] - o[i];
    cross3(w, d, t1);
    for (int i = 0; i < 3; i++)
        v[i] = vo[i] + t1[i];
    cross3(alpha, d, t1);
    for (int i = 0; i < 3; i++)
        t3[i] = v[i] - vo[i];
    cross3(w, t3, t2);
    for (int i = 0; i < 3; i++)
        a[i] = ao[i] + t1[i] + t2[i];
}

/* A body's inertia (3 x 3, row-major, in its own axes) in the world: R I R^T. */
static void rotated_inertia(const double rot[3][3], const double *body_inertia, double out[3][3])
{
    double body[3][3], tmp[3][3], rt[3][3];
    memcpy(body, body_inertia, sizeof body);
    matmul3(rot, (const double (*)[3])body, tmp);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            rt[i][j] = rot[j][i];
    matmul3((const double (*)[3])tmp, (const double (*)[3])rt, out);
}

/* NaN-propagating clamps, as torch.clamp / minimum / maximum. */
static double max_nan(double x, double lo) { return (x != x) ? x : (x < lo ? lo : x); }
static double min_nan(double x, double hi) { return (x != x) ? x : (x > hi ? hi : x); }
static double clamp_nan(double x, double lo, double hi) { return min_nan(max_nan(x, lo), hi); }

/* Inverse of a 3 x 3 matrix by its adjugate. */
static void inv3(const double m[3][3], double out[3][3])
{
    double c00 = m[1][1] * m[2][2] - m[1][2] * m[2][1];
    double c01 = m[1][2] * m[2][0] - m[1][0] * m[2][2];
    double c02 = m[1][0] * m[2][1] - m[1][1] * m[2][0];
    double det = m[0][0] * c00 + m[0][1] * c01 + m[0][2] * c02;
    double s = 1.0 / det;
    out[0][0] = c00 * s;
    out[0][1] = (m[0][2] * m[2][1] - m[0][1] * m[2][2]) * s;
    out[0][2] = (m[0][1] * m[1][2] - m[0][2] * m[1][1]) * s;
    out[1][0] = c01 * s;
    out[1][1] = (m[0][0] * m[2][2] - m[0][2] * m[2][0]) * s;
    out[1][2] = (m[0][2] * m[1][0] - m[0][0] * m[1][2]) * s;
    out[2][0] = c02 * s;
    out[2][1] = (m[0][1] * m[2][0] - m[0][0] * m[2][1]) * s;
    out[2][2] = (m[0][0] * m[1][1] - m[0][1] * m[1][0]) * s;
}

/* Inverse of a 6 x 6 matrix: Gauss-Jordan with partial pivoting (NaN input gives NaN out,
 * never an out-of-range index). */
static void inv6(const double m[6][6], double out[6][6])
{
    double a[6][12];
    for (int i = 0; i < 6; i++) {
        for (int j = 0; j < 6; j++) {
            a[i][j] = m[i][j];
            a[i][6 + j] = (i == j) ? 1.0 : 0.0;
        }
    }
    for (int k = 0; k < 6; k++) {
        int p = k;
        double best = fabs(a[k][k]);
        for (int i = k + 1; i < 6; i++) {
            if (fabs(a[i][k]) > best) {
                best = fabs(a[i][k]);
                p = i;
            }
        }
        if (p != k) {
            double t[12];
            memcpy(t, a[k], sizeof t);
            memcpy(a[k], a[p], sizeof t);
            memcpy(a[p], t, sizeof t);
        }
        double s = 1.0 / a[k][k];
        for (int j = 0; j < 12; j++)
            a[k][j] *= s;
        for (int i = 0; i < 6; i++) {
            if (i == k)
                continue;
            double f = a[i][k];
            if (f == 0.0)
                continue;
            for (int j = 0; j < 12; j++)
                a[i][j] -= f * a[k][j];
        }
    }
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++)
            out[i][j] = a[i][6 + j];
}

static void matvec6(const double m[6][6], const double x[6], double out[6])
{
    double r[6];
    for (int i = 0; i < 6; i++) {
        double s = 0.0;
        for (int j = 0; j < 6; j++)
            s += m[i][j] * x[j];
        r[i] = s;
    }
    memcpy(out, r, sizeof r);
}

/* ---- dynamics (TorchHexapodSimulator.dynamics) --------------------------------------- */

static void dynamics(const double *c, const double rot[3][3], const double pos[3], const double *q,
                     const double *v, Dynamics *d)
{
    const double *w0 = v, *v0 = v + 3;
    const double grav[3] = {0.0, 0.0, -c[C_GRAVITY]};
    const double hl = c[C_HIP_LENGTH], fl = c[C_FEMUR_LENGTH];
    const double fx = c[C_FOOT_OFFSET], fz = c[C_FOOT_OFFSET + 2];
    double rot_in[3][3] = {{0.0}}, first[3] = {0.0}, gw[3] = {0.0}, gv[3] = {0.0};

    for (int l = 0; l < LEGS; l++) {
        const double *ql = q + 3 * l, *qd = v + 6 + 3 * l;
        const double *masses = c + C_MASSES + 3 * l;
        double yaw = ql[0] + c[C_HIP_YAW + l];
        double cy = cos(yaw), sy = sin(yaw);
        double p2 = ql[1], p3 = ql[1] - ql[2];
        double cps[3] = {1.0, cos(p2), cos(p3)}, sps[3] = {0.0, sin(p2), sin(p3)};
        double rl[3][3][3];       /* world rotation of each link: R Rz(yaw) Ry(p) */
        for (int n = 0; n < 3; n++) {
            double cp = cps[n], sp = sps[n];
            double base[3][3] = {{cy * cp, -sy, cy * sp}, {sy * cp, cy, sy * sp}, {-sp, 0.0, cp}};
            matmul3(rot, base, rl[n]);
        }
        double org[3][3], ax[3][3], com[3][3], inert[3][3][3], feet[3], bottom[3];
        double hx = c[C_HIP_XY + 2 * l], hy = c[C_HIP_XY + 2 * l + 1];
        for (int i = 0; i < 3; i++)
            org[0][i] = pos[i] + (rot[i][0] * hx + rot[i][1] * hy + rot[i][2] * 0.0);
        for (int i = 0; i < 3; i++)
            org[1][i] = org[0][i] + hl * rl[0][i][0];
        for (int i = 0; i < 3; i++)
            org[2][i] = org[1][i] + fl * rl[1][i][0];
        for (int i = 0; i < 3; i++) {
            ax[0][i] = rot[i][2];
            ax[1][i] = rl[0][i][1];
            ax[2][i] = -rl[0][i][1];
        }
        for (int n = 0; n < 3; n++) {
            double lc[3];
            matvec3(rl[n], c + C_COMS + 9 * l + 3 * n, lc);
            for (int i = 0; i < 3; i++)
                com[n][i] = org[n][i] + lc[i];
            rotated_inertia((const double (*)[3])rl[n], c + C_INERTIAS + 27 * l + 9 * n, inert[n]);
        }
        for (int i = 0; i < 3; i++)
            feet[i] = org[2][i] + fx * rl[2][i][0] + fz * rl[2][i][2];
        memcpy(bottom, feet, sizeof feet);
        bottom[2] -= c[C_FOOT_RADIUS];

        /* Velocities and velocity-product accelerations down the leg. */
        double wp[3], ap[3] = {0.0, 0.0, 0.0}, vo[3], ao[3], t1[3], t2[3];
        double lw[3][3], lal[3][3], la[3][3];
        memcpy(wp, w0, sizeof wp);
        for (int i = 0; i < 3; i++)
            t1[i] = org[0][i] - pos[i];
        cross3(w0, t1, t2);
        for (int i = 0; i < 3; i++)
            vo[i] = v0[i] + t2[i];
        for (int i = 0; i < 3; i++)
            t1[i] = vo[i] - v0[i];
        cross3(w0, t1, ao);
        for (int n = 0; n < 3; n++) {
            double wj[3], wn[3], an[3], vc[3], ac[3];
            for (int i = 0; i < 3; i++)
                wj[i] = ax[n][i] * qd[n];
            for (int i = 0; i < 3; i++)
                wn[i] = wp[i] + wj[i];
            cross3(wp, wj, t1);
            for (int i = 0; i < 3; i++)
                an[i] = ap[i] + t1[i];
            point_motion(wn, an, vo, ao, com[n], org[n], vc, ac);
            memcpy(lw[n], wn, sizeof wn);
            memcpy(lal[n], an, sizeof an);
            memcpy(la[n], ac, sizeof ac);
            if (n < 2) {  /* next joint origin, a point of this link */
                double vn[3], an_next[3];
                point_motion(wn, an, vo, ao, org[n + 1], org[n], vn, an_next);
                memcpy(vo, vn, sizeof vn);
                memcpy(ao, an_next, sizeof an_next);
            }
            memcpy(wp, wn, sizeof wn);
            memcpy(ap, an, sizeof an);
        }

        /* Mass-matrix blocks: joint j moves link i >= j with angular velocity a_j and CoM
         * velocity a_j x (p_i - o_j); (i, j) with j > i are zero (the torch code adds those
         * zeros, which leaves every sum as it is: they are skipped here). */
        double wv[3][3][3], vv[3][3][3], iw[3][3][3], dc[3][3];
        for (int i = 0; i < 3; i++) {
            for (int j = 0; j <= i; j++) {
                double lever[3];
                for (int k = 0; k < 3; k++)
                    lever[k] = com[i][k] - org[j][k];
                cross3(ax[j], lever, vv[i][j]);
                memcpy(wv[i][j], ax[j], sizeof wv[i][j]);
                matvec3(inert[i], wv[i][j], iw[i][j]);
            }
            for (int k = 0; k < 3; k++)
                dc[i][k] = com[i][k] - pos[k];
        }
        for (int j = 0; j < 3; j++) {
            for (int k = 0; k < 3; k++) {
                double s = 0.0;
                for (int i = (j > k ? j : k); i < 3; i++)
                    s += dot3(wv[i][j], iw[i][k]) + masses[i] * dot3(vv[i][j], vv[i][k]);
                d->m_qq[l][j][k] = s;
            }
        }
        for (int j = 0; j < 3; j++) {
            double lin[3] = {0.0, 0.0, 0.0}, ang[3] = {0.0, 0.0, 0.0}, cv[3];
            for (int i = j; i < 3; i++) {
                cross3(dc[i], vv[i][j], cv);
                for (int k = 0; k < 3; k++) {
                    lin[k] += masses[i] * vv[i][j][k];
                    ang[k] += iw[i][j][k] + masses[i] * cv[k];
                }
            }
            for (int k = 0; k < 3; k++) {
                d->m_bq[l][k][j] = ang[k];
                d->m_bq[l][3 + k][j] = lin[k];
            }
        }
        /* Composite inertia of the leg about the base origin, and g - C v. */
        double fw[3][3], fv[3][3];
        for (int i = 0; i < 3; i++) {
            double m = masses[i], d2 = dot3(dc[i], dc[i]);
            for (int a = 0; a < 3; a++) {
                for (int b = 0; b < 3; b++)
                    rot_in[a][b] += inert[i][a][b] + m * (d2 * (a == b ? 1.0 : 0.0) - dc[i][a] * dc[i][b]);
                first[a] += m * dc[i][a];
            }
            double ia[3], iwv[3], wiw[3];
            matvec3(inert[i], lal[i], ia);
            matvec3(inert[i], lw[i], iwv);
            cross3(lw[i], iwv, wiw);
            for (int k = 0; k < 3; k++) {
                fw[i][k] = -(ia[k] + wiw[k]);
                fv[i][k] = m * (grav[k] - la[i][k]);
            }
            double cf[3];
            cross3(dc[i], fv[i], cf);
            for (int k = 0; k < 3; k++) {
                gw[k] += fw[i][k] + cf[k];
                gv[k] += fv[i][k];
            }
        }
        for (int j = 0; j < 3; j++) {
            double s = 0.0;
            for (int i = j; i < 3; i++)
                s += dot3(wv[i][j], fw[i]) + dot3(vv[i][j], fv[i]);
            d->g_q[l][j] = s;
        }
        /* Contact Jacobian at the sphere bottom (a point of the tibia). */
        double db[3];
        for (int k = 0; k < 3; k++)
            db[k] = bottom[k] - pos[k];
        double (*jb)[6] = d->jc_base[l];
        jb[0][0] = 0.0;    jb[0][1] = db[2];  jb[0][2] = -db[1];
        jb[1][0] = -db[2]; jb[1][1] = 0.0;    jb[1][2] = db[0];
        jb[2][0] = db[1];  jb[2][1] = -db[0]; jb[2][2] = 0.0;
        for (int r = 0; r < 3; r++)
            for (int k = 0; k < 3; k++)
                jb[r][3 + k] = (r == k) ? 1.0 : 0.0;
        for (int j = 0; j < 3; j++) {
            double lever[3], cv[3];
            for (int k = 0; k < 3; k++)
                lever[k] = bottom[k] - org[j][k];
            cross3(ax[j], lever, cv);
            for (int r = 0; r < 3; r++)
                d->jc_leg[l][r][j] = cv[r];
        }
        d->height[l] = feet[2];
    }

    /* Trunk (CoM at the base origin). */
    double it[3][3];
    rotated_inertia(rot, c + C_TRUNK_INERTIA, it);
    double mt = c[C_TRUNK_MASS], lm = c[C_LEG_MASS];
    double skew[3][3] = {{0.0, -first[2], first[1]}, {first[2], 0.0, -first[0]}, {-first[1], first[0], 0.0}};
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            double e = (i == j) ? 1.0 : 0.0;
            d->m_bb[i][j] = rot_in[i][j] + it[i][j];
            d->m_bb[i][3 + j] = skew[i][j];
            d->m_bb[3 + i][j] = -skew[i][j];
            d->m_bb[3 + i][3 + j] = lm * e + mt * e;
        }
    }
    double iw0[3], wiw0[3];
    matvec3(it, w0, iw0);
    cross3(w0, iw0, wiw0);
    for (int k = 0; k < 3; k++) {
        d->g_b[k] = gw[k] - wiw0[k];
        d->g_b[3 + k] = gv[k] + mt * grav[k];
    }
}

/* ---- the mass matrix restricted to the free joints (HexapodStep.factor) ---- */

typedef struct {
    double a[LEGS][3][3];       /* inverse of each leg's free block (zero on held rows/columns) */
    double m_bq[LEGS][6][3];    /* base-leg blocks, held columns zeroed */
    double mbqa[LEGS][6][3];    /* m_bq a */
    double s_inv[6][6];         /* inverse Schur complement on the base */
} Factors;

static void factor(const Dynamics *d, const double *fm, Factors *f)
{
    double s[6][6];
    memcpy(s, d->m_bb, sizeof s);
    for (int l = 0; l < LEGS; l++) {
        const double *m = fm + 3 * l;
        double mq[3][3], inv[3][3];
        if (m[0] == 0.0 && m[1] == 0.0 && m[2] == 0.0) {
            /* every joint of the leg held: its blocks are zero and add nothing */
            memset(f->a[l], 0, sizeof f->a[l]);
            memset(f->m_bq[l], 0, sizeof f->m_bq[l]);
            memset(f->mbqa[l], 0, sizeof f->mbqa[l]);
            continue;
        }
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                mq[i][j] = d->m_qq[l][i][j] * (m[i] * m[j]) + ((i == j) ? 1.0 - m[i] : 0.0);
        inv3(mq, inv);
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                f->a[l][i][j] = inv[i][j] * (m[i] * m[j]);
        for (int r = 0; r < 6; r++)
            for (int j = 0; j < 3; j++)
                f->m_bq[l][r][j] = d->m_bq[l][r][j] * m[j];
        for (int r = 0; r < 6; r++)
            for (int j = 0; j < 3; j++)
                f->mbqa[l][r][j] = f->m_bq[l][r][0] * f->a[l][0][j] + f->m_bq[l][r][1] * f->a[l][1][j]
                                   + f->m_bq[l][r][2] * f->a[l][2][j];
        for (int r = 0; r < 6; r++)
            for (int k = 0; k < 6; k++)
                s[r][k] -= f->mbqa[l][r][0] * f->m_bq[l][k][0] + f->mbqa[l][r][1] * f->m_bq[l][k][1]
                           + f->mbqa[l][r][2] * f->m_bq[l][k][2];
    }
    inv6(s, f->s_inv);
}

/* M_ff x = y with the factors (HexapodStep.solve_factored). */
static void solve_factored(const Factors *f, const double y_b[6], const double y_q[NJ], double x_b[6],
                           double x_q[NJ])
{
    double r[6];
    memcpy(r, y_b, sizeof r);
    for (int l = 0; l < LEGS; l++)
        for (int i = 0; i < 6; i++)
            r[i] -= f->mbqa[l][i][0] * y_q[3 * l] + f->mbqa[l][i][1] * y_q[3 * l + 1]
                    + f->mbqa[l][i][2] * y_q[3 * l + 2];
    matvec6(f->s_inv, r, x_b);
    for (int l = 0; l < LEGS; l++) {
        double t[3];
        for (int j = 0; j < 3; j++) {
            double s = 0.0;
            for (int i = 0; i < 6; i++)
                s += f->m_bq[l][i][j] * x_b[i];
            t[j] = y_q[3 * l + j] - s;
        }
        for (int j = 0; j < 3; j++)
            x_q[3 * l + j] = f->a[l][j][0] * t[0] + f->a[l][j][1] * t[1] + f->a[l][j][2] * t[2];
    }
}

/* ---- one time step ---------------------------------------------------------------------- */

typedef struct {                /* an active-set pass's linear algebra (TorchHexapodSimulator lin) */
    double x_b[6], vel_q[NJ];
    double kmat[LEGS][3][6];
    double s_inv[6][6];
    double ha[LEGS][3][3];      /* h_f a: leg part of the contact response (later passes) */
    Factors f;
    int first;
} Pass;

typedef struct {                /* the step's context (TorchHexapodSimulator ctx) */
    Dynamics dyn;
    double p_b[6], p_q[NJ], target[NJ], lo[NJ], hi[NJ], target_n[LEGS];
    int feet[LEGS], nfeet;      /* the feet on the floor (depth > 0), in order */
} Context;

/* One Gauss-Seidel update of the normal row nr (impulse >= 0, velocity >= goal) on the n
 * contact rows: updates vel and lam, returns the new normal impulse. */
static double normal_row(int nr, int n, double wt[][NJ], double *vel, double *lam, const double *goal,
                         const double *inv_diag)
{
    double nw = max_nan(lam[nr] - (vel[nr] - goal[nr]) * inv_diag[nr], 0.0);
    double delta = nw - lam[nr];
    for (int a = 0; a < n; a++)
        vel[a] = vel[a] + wt[nr][a] * delta;
    lam[nr] = nw;
    return nw;
}

/* Principal pivoting (tasks/hexapod/pivoting.py, solve_box_lcp) on the n contact rows:
 * w = c + A x with A = W + CFM diag(W), c = free velocity - goal; x in [lo, hi], rows with
 * lo = hi at 0. From the sweeps' impulses lm; on success lm holds the solution and 1 is
 * returned, else lm is left as it is and 0 is returned (at most max_pivots solves, or a
 * non-finite solve). */
static int pivot_solve(int n, double wt[][NJ], const double *u, const double *goal, const double *lo,
                       const double *hi, double *lm, int64_t max_pivots)
{
    double a[NJ][NJ], c[NJ], x[NJ], chol[NJ][NJ], y[NJ];
    int side[NJ], fixed[NJ], free_rows[NJ], best = n + 1;
    for (int i = 0; i < n; i++) {
        for (int j = 0; j < n; j++)
            a[i][j] = wt[j][i];
        a[i][i] = a[i][i] + a[i][i] * CFM;
        c[i] = u[i] - goal[i];
        fixed[i] = lo[i] >= hi[i];
        side[i] = (fixed[i] || lm[i] <= lo[i]) ? -1 : (lm[i] >= hi[i] ? 1 : 0);
    }
    for (int64_t it = 0; it < max_pivots; it++) {
        int nf = 0, finite = 1;
        for (int i = 0; i < n; i++) {
            if (side[i] == 0)
                free_rows[nf++] = i;
            x[i] = fixed[i] ? 0.0 : (side[i] < 0 ? lo[i] : hi[i]);
        }
        /* A_FF x_F = -c_F - A_FB x_B by Cholesky (A is positive definite). */
        for (int p = 0; p < nf; p++) {
            int i = free_rows[p];
            double s = -c[i];
            for (int j = 0; j < n; j++)
                if (side[j] != 0)
                    s -= a[i][j] * x[j];
            y[p] = s;
            for (int q = 0; q <= p; q++) {
                double t = a[i][free_rows[q]];
                for (int k = 0; k < q; k++)
                    t -= chol[p][k] * chol[q][k];
                if (q < p)
                    chol[p][q] = t / chol[q][q];
                else if (t > 0.0)
                    chol[p][p] = sqrt(t);
                else
                    finite = 0, chol[p][p] = NAN;
            }
        }
        for (int p = 0; p < nf; p++) {
            for (int k = 0; k < p; k++)
                y[p] -= chol[p][k] * y[k];
            y[p] /= chol[p][p];
        }
        for (int p = nf - 1; p >= 0; p--) {
            for (int k = p + 1; k < nf; k++)
                y[p] -= chol[k][p] * y[k];
            y[p] /= chol[p][p];
            x[free_rows[p]] = y[p];
        }
        /* Broken rows (-1 below lo, +1 above hi, 2 wrong velocity sign) and how far each is
         * from its condition, in N s. */
        int count = 0, last = -1, furthest = 0, broken[NJ];
        double far = 0.0;
        for (int i = 0; i < n; i++) {
            double w = c[i];
            for (int j = 0; j < n; j++)
                w += a[i][j] * x[j];
            finite = finite && isfinite(x[i]);
            int out_low = side[i] == 0 && x[i] < lo[i] - TOLERANCE, out_high = side[i] == 0 && x[i] > hi[i] + TOLERANCE;
            int wrong_sign = !fixed[i] && ((side[i] < 0 && w < -TOLERANCE) || (side[i] > 0 && w > TOLERANCE));
            broken[i] = out_low ? -1 : (out_high ? 1 : (wrong_sign ? 2 : 0));
            double distance = out_low ? lo[i] - x[i] : (out_high ? x[i] - hi[i] : (wrong_sign ? fabs(w) / a[i][i] : 0.0));
            if (distance > far) {
                far = distance;
                furthest = i;
            }
            if (broken[i]) {
                count++;
                last = i;
            }
        }
        if (!finite)
            return 0;
        if (count == 0) {
            for (int i = 0; i < n; i++)
                lm[i] = x[i] < lo[i] ? lo[i] : (x[i] > hi[i] ? hi[i] : x[i]);   /* within TOLERANCE */
            return 1;
        }
        /* The furthest row changes side while the count falls below its best, else the last
         * broken row (Murty's rule). */
        int move = count < best ? furthest : last;
        best = count < best ? count : best;
        side[move] = broken[move] == 2 ? 0 : broken[move];
    }
    return 0;
}

/* Projected Gauss-Seidel sweeps (HexapodStep.sweep x iterations) on the n contact rows: per
 * foot the normal row (impulse >= 0, velocity >= target), then friction x and y within +-mu
 * normal, or +-mu normals[leg] if given; frictionless: the friction rows in the first sweep only. */
static void sweep_contacts(const Context *cx, const Options *o, int n, double wt[][NJ], double *vel, double *lm,
                           const double *goal, const double *inv_diag, const double *normals, int frictionless)
{
    double mu = o->friction;
    for (int it = 0; it < o->iterations; it++) {
        for (int k = 0; k < cx->nfeet; k++) {
            int nr = 3 * k + 2;
            double nw = normal_row(nr, n, wt, vel, lm, goal, inv_diag);
            if (frictionless && it > 0)
                continue;
            double bound = normals ? mu * normals[cx->feet[k]] : mu * nw;
            for (int r = nr - 2; r < nr; r++) {
                double fr = clamp_nan(lm[r] - vel[r] * inv_diag[r], -bound, bound);
                double delta = fr - lm[r];
                for (int a = 0; a < n; a++)
                    vel[a] = vel[a] + wt[r][a] * delta;
                lm[r] = fr;
            }
        }
    }
}

/* The contact problem solved exactly from the sweeps' impulses lm (TorchHexapodSimulator._pivot):
 * friction within +-mu normals[leg], normal impulse >= 0; frictionless: friction rows at 0. */
static void pivot_contacts(const Context *cx, const Options *o, int n, double wt[][NJ], const double *u,
                           const double *goal, const double *normals, int frictionless, double *lm)
{
    double lo[NJ], hi[NJ];
    for (int k = 0; k < cx->nfeet; k++) {
        double bound = o->friction * normals[cx->feet[k]];
        lo[3 * k] = lo[3 * k + 1] = -bound;
        hi[3 * k] = hi[3 * k + 1] = bound;
        lo[3 * k + 2] = 0.0;
        hi[3 * k + 2] = INFINITY;
        if (frictionless)
            lm[3 * k] = lm[3 * k + 1] = 0.0;   /* bound 0 (the sweeps have set them so, if any ran) */
    }
    pivot_solve(n, wt, u, goal, lo, hi, lm, o->pivots);
}

/* Pass set-up (HexapodStep.pass_setup, contact_problem), Gauss-Seidel (sweep_contacts) and,
 * with pivots, the exact solve (pivot_contacts) on the contact rows of the feet on the floor.
 * lam (18) in: the warm start; out: the impulses. frictionless (normals all zero): the sweeps
 * after the first skip the friction rows, which the first has set to zero
 * (TorchHexapodSimulator._sweeps). */
static void pass_solve(const Context *cx, const Options *o, const int *held, const double *fixed,
                       const double *normals, int frictionless, double *lam, Pass *ps, int first)
{
    const Dynamics *d = &cx->dyn;
    double q_held[NJ], y_b[6], y_q[NJ], x_q[NJ];
    ps->first = first;
    for (int j = 0; j < NJ; j++)
        q_held[j] = cx->target[j] * (held[j] ? 1.0 : 0.0);
    for (int i = 0; i < 6; i++) {
        double s = 0.0;
        for (int l = 0; l < LEGS; l++)
            s += d->m_bq[l][i][0] * q_held[3 * l] + d->m_bq[l][i][1] * q_held[3 * l + 1]
                 + d->m_bq[l][i][2] * q_held[3 * l + 2];
        y_b[i] = cx->p_b[i] - s;
    }
    if (first) {  /* all joints held: one rigid body, 6 x 6 composite inertia */
        inv6(d->m_bb, ps->s_inv);
        matvec6(ps->s_inv, y_b, ps->x_b);
        for (int j = 0; j < NJ; j++)
            ps->vel_q[j] = 0.0 + q_held[j];
        memcpy(ps->kmat, d->jc_base, sizeof ps->kmat);
    } else {
        double fm[NJ];
        for (int j = 0; j < NJ; j++)
            fm[j] = held[j] ? 0.0 : 1.0;
        for (int l = 0; l < LEGS; l++)
            for (int j = 0; j < 3; j++)
                y_q[3 * l + j] = cx->p_q[3 * l + j] + fixed[3 * l + j]
                                 - (d->m_qq[l][j][0] * q_held[3 * l] + d->m_qq[l][j][1] * q_held[3 * l + 1]
                                    + d->m_qq[l][j][2] * q_held[3 * l + 2]);
        factor(d, fm, &ps->f);
        memcpy(ps->s_inv, ps->f.s_inv, sizeof ps->s_inv);
        solve_factored(&ps->f, y_b, y_q, ps->x_b, x_q);
        for (int j = 0; j < NJ; j++)
            ps->vel_q[j] = x_q[j] + q_held[j];
        /* K = g - h_f a m_bq^T per leg (only the legs on the floor are needed). */
        for (int k = 0; k < cx->nfeet; k++) {
            int l = cx->feet[k];
            if (held[3 * l] && held[3 * l + 1] && held[3 * l + 2]) {  /* h_f = 0 */
                memset(ps->ha[l], 0, sizeof ps->ha[l]);
                memcpy(ps->kmat[l], d->jc_base[l], sizeof ps->kmat[l]);
                continue;
            }
            for (int r = 0; r < 3; r++)
                for (int j = 0; j < 3; j++)
                    ps->ha[l][r][j] = (d->jc_leg[l][r][0] * fm[3 * l]) * ps->f.a[l][0][j]
                                      + (d->jc_leg[l][r][1] * fm[3 * l + 1]) * ps->f.a[l][1][j]
                                      + (d->jc_leg[l][r][2] * fm[3 * l + 2]) * ps->f.a[l][2][j];
            for (int r = 0; r < 3; r++)
                for (int i = 0; i < 6; i++)
                    ps->kmat[l][r][i] = d->jc_base[l][r][i]
                                        - (ps->ha[l][r][0] * ps->f.m_bq[l][i][0] + ps->ha[l][r][1] * ps->f.m_bq[l][i][1]
                                           + ps->ha[l][r][2] * ps->f.m_bq[l][i][2]);
        }
    }

    int n = 3 * cx->nfeet;
    if (n == 0)
        return;
    /* Delassus operator W = K S^-1 K^T (+ per-leg h_f a h_f^T) on the rows of the feet on
     * the floor; wt[col][row] = W[row][col]. */
    double ks[NJ][6], wt[NJ][NJ], u[NJ], vel[NJ], lm[NJ], goal[NJ], inv_diag[NJ];
    const double *krow[NJ];
    for (int k = 0; k < cx->nfeet; k++)
        for (int r = 0; r < 3; r++)
            krow[3 * k + r] = ps->kmat[cx->feet[k]][r];
    for (int a = 0; a < n; a++)
        for (int i = 0; i < 6; i++) {
            double s = 0.0;
            for (int m = 0; m < 6; m++)
                s += krow[a][m] * ps->s_inv[m][i];
            ks[a][i] = s;
        }
    for (int a = 0; a < n; a++)
        for (int b = 0; b < n; b++) {
            double s = 0.0;
            for (int i = 0; i < 6; i++)
                s += ks[a][i] * krow[b][i];
            wt[b][a] = s;
        }
    if (!first) {
        for (int k = 0; k < cx->nfeet; k++) {
            int l = cx->feet[k];
            double hf[3][3];
            if (held[3 * l] && held[3 * l + 1] && held[3 * l + 2])
                continue;
            for (int r = 0; r < 3; r++)
                for (int j = 0; j < 3; j++)
                    hf[r][j] = d->jc_leg[l][r][j] * (held[3 * l + j] ? 0.0 : 1.0);
            for (int r = 0; r < 3; r++)
                for (int s = 0; s < 3; s++)
                    wt[3 * k + s][3 * k + r] += ps->ha[l][r][0] * hf[s][0] + ps->ha[l][r][1] * hf[s][1]
                                                + ps->ha[l][r][2] * hf[s][2];
        }
    }
    /* Free velocities of the contact rows, warm start (lam of the feet on the floor). */
    for (int k = 0; k < cx->nfeet; k++) {
        int l = cx->feet[k];
        for (int r = 0; r < 3; r++) {
            double s = 0.0, t = 0.0;
            for (int i = 0; i < 6; i++)
                s += d->jc_base[l][r][i] * ps->x_b[i];
            for (int j = 0; j < 3; j++)
                t += d->jc_leg[l][r][j] * ps->vel_q[3 * l + j];
            u[3 * k + r] = s + t;
            lm[3 * k + r] = lam[3 * l + r] * 1.0;
            goal[3 * k + r] = (r == 2) ? cx->target_n[l] : 0.0;
        }
    }
    for (int a = 0; a < n; a++) {
        double s = 0.0;
        for (int b = 0; b < n; b++)
            s += wt[b][a] * lm[b];
        vel[a] = u[a] + s;
        inv_diag[a] = o->relaxation / (wt[a][a] * (1 + 1e-5));
    }
    sweep_contacts(cx, o, n, wt, vel, lm, goal, inv_diag, normals, frictionless);
    if (o->pivots > 0 && normals)  /* TorchHexapodSimulator._pivot */
        pivot_contacts(cx, o, n, wt, u, goal, normals, frictionless, lm);
    for (int k = 0; k < cx->nfeet; k++)
        for (int r = 0; r < 3; r++)
            lam[3 * cx->feet[k] + r] = lm[3 * k + r];
}

/* End of a pass (HexapodStep.pass_finish, update_active_set, project_released): velocities v_b, v_q
 * from the impulses; returns whether the active set changed (0 on the last pass). */
static int pass_finish(const Context *cx, const double *c, const Pass *ps, const double *lam, int last,
                       int *held, double *fixed, double v_b[6], double v_q[NJ])
{
    const Dynamics *d = &cx->dyn;
    double kl[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0}, d_b[6];
    for (int k = 0; k < cx->nfeet; k++) {
        int l = cx->feet[k];
        for (int i = 0; i < 6; i++)
            kl[i] += ps->kmat[l][0][i] * lam[3 * l] + ps->kmat[l][1][i] * lam[3 * l + 1]
                     + ps->kmat[l][2][i] * lam[3 * l + 2];
    }
    matvec6(ps->s_inv, kl, d_b);
    for (int i = 0; i < 6; i++)
        v_b[i] = ps->x_b[i] + d_b[i];
    if (ps->first) {
        for (int j = 0; j < NJ; j++)
            v_q[j] = ps->vel_q[j] + 0.0;
    } else {
        for (int l = 0; l < LEGS; l++) {
            double t[3];
            if (held[3 * l] && held[3 * l + 1] && held[3 * l + 2]) {  /* a = 0 */
                for (int j = 0; j < 3; j++)
                    v_q[3 * l + j] = ps->vel_q[3 * l + j] + 0.0;
                continue;
            }
            for (int j = 0; j < 3; j++) {
                double fj = held[3 * l + j] ? 0.0 : 1.0, h = 0.0, m = 0.0;
                for (int r = 0; r < 3; r++)
                    h += d->jc_leg[l][r][j] * fj * lam[3 * l + r];
                for (int i = 0; i < 6; i++)
                    m += ps->f.m_bq[l][i][j] * d_b[i];
                t[j] = h - m;
            }
            for (int j = 0; j < 3; j++)
                v_q[3 * l + j] = ps->vel_q[3 * l + j]
                                 + (ps->f.a[l][j][0] * t[0] + ps->f.a[l][j][1] * t[1] + ps->f.a[l][j][2] * t[2]);
        }
    }
    if (last) {
        double guard = c[C_SPEED_GUARD];
        for (int j = 0; j < NJ; j++) {
            double x = v_q[j];
            if (!held[j] && fixed[j] >= cx->hi[j])
                x = min_nan(x, cx->target[j]);
            if (!held[j] && fixed[j] <= cx->lo[j])
                x = max_nan(x, cx->target[j]);
            v_q[j] = clamp_nan(x, -guard, guard);
        }
        return 0;
    }
    /* Impulses the held joints needed: rows of M v+ - p - J^T lam. */
    int changed = 0;
    for (int l = 0; l < LEGS; l++) {
        for (int j = 0; j < 3; j++) {
            int idx = 3 * l + j;
            double s = 0.0, m = 0.0, h = 0.0;
            for (int i = 0; i < 6; i++)
                s += d->m_bq[l][i][j] * v_b[i];
            for (int k = 0; k < 3; k++)
                m += d->m_qq[l][j][k] * v_q[3 * l + k];
            for (int r = 0; r < 3; r++)
                h += d->jc_leg[l][r][j] * lam[3 * l + r];
            double lj = s + m - cx->p_q[idx] - h;
            int is_held = held[idx], is_free = !is_held;
            double hi = cx->hi[idx], lo = cx->lo[idx], tg = cx->target[idx], fx = fixed[idx];
            int over = is_held && lj > hi, under = is_held && lj < lo;
            int rehold = is_free && ((fx >= hi && v_q[idx] > tg + 1e-9) || (fx <= lo && v_q[idx] < tg - 1e-9));
            fx = over ? hi : (under ? lo : fx);
            if (isinf(fx) || rehold)
                fx = 0.0;
            fixed[idx] = fx;
            held[idx] = (is_held && !(over || under)) || rehold;
            changed |= over || under || rehold;
        }
    }
    return changed;
}

/* Active-set passes (TorchHexapodSimulator._passes): the first with every joint held, then
 * while the set changes; friction bounded by mu x the solution's normals, or mu x normals[leg]
 * (non-NULL; frictionless: all zero). lam (18): warm start in, impulses out. */
static void solve_passes(const Context *cx, const double *c, const Options *o, const double *normals,
                         int frictionless, double *lam, double v_b[6], double v_q[NJ])
{
    int held[NJ];
    double fixed[NJ];
    Pass ps;
    for (int j = 0; j < NJ; j++) {
        held[j] = 1;
        fixed[j] = 0.0;
    }
    pass_solve(cx, o, held, fixed, normals, frictionless, lam, &ps, 1);
    int changed = pass_finish(cx, c, &ps, lam, o->passes <= 1, held, fixed, v_b, v_q);
    for (int64_t attempt = 1; attempt < o->passes && changed; attempt++) {
        int last = attempt == o->passes - 1;
        pass_solve(cx, o, held, fixed, normals, frictionless, lam, &ps, 0);
        changed = pass_finish(cx, c, &ps, lam, last, held, fixed, v_b, v_q);
    }
}

static void step(const double *c, const Options *o, const double *targets, double rot[3][3], double pos[3],
                 double *q, double *v, double *lam)
{
    Context cx;
    Dynamics *d = &cx.dyn;
    double dt = o->dt, vmax = c[C_VELOCITY_LIMIT], bound = o->servo_bound;
    double cmd[NJ], v_free[NV];
    for (int j = 0; j < NJ; j++)
        cmd[j] = clamp_nan((targets[j] - q[j]) / (PI_D * dt), -vmax, vmax);
    dynamics(c, (const double (*)[3])rot, pos, q, v, d);
    /* Unconstrained step v' = v + dt M^-1 (g - C v). */
    {
        static const double all_free[NJ] = {1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1};
        Factors f;
        double acc_b[6], acc_q[NJ];
        factor(d, all_free, &f);
        double g_q[NJ];
        memcpy(g_q, d->g_q, sizeof g_q);
        solve_factored(&f, d->g_b, g_q, acc_b, acc_q);
        for (int i = 0; i < 6; i++)
            v_free[i] = v[i] + dt * acc_b[i];
        for (int j = 0; j < NJ; j++)
            v_free[6 + j] = v[6 + j] + dt * acc_q[j];
    }
    /* Joint rows: servo row, or a velocity-limit row replacing it for the step. */
    for (int j = 0; j < NJ; j++) {
        double qd = v_free[6 + j];
        int lower = (qd < -vmax) && o->velocity_limit_rows, upper = (qd > vmax) && o->velocity_limit_rows;
        cx.target[j] = lower ? -vmax : (upper ? vmax : cmd[j]);
        cx.lo[j] = upper ? -INFINITY : (lower ? 0.0 : -bound);
        cx.hi[j] = lower ? INFINITY : (upper ? 0.0 : bound);
    }
    /* Contacts of the penetrating foot spheres. */
    cx.nfeet = 0;
    for (int l = 0; l < LEGS; l++) {
        double depth = c[C_FOOT_RADIUS] - d->height[l];
        cx.target_n[l] = min_nan(o->erp * depth / dt, o->max_erv);
        if (depth > 0)
            cx.feet[cx.nfeet++] = l;
        else
            lam[3 * l] = lam[3 * l + 1] = lam[3 * l + 2] = 0.0;   /* no warm start off the floor */
    }
    /* Momentum of the unconstrained velocity. */
    for (int i = 0; i < 6; i++) {
        double s = 0.0, t = 0.0;
        for (int k = 0; k < 6; k++)
            s += d->m_bb[i][k] * v_free[k];
        for (int l = 0; l < LEGS; l++)
            t += d->m_bq[l][i][0] * v_free[6 + 3 * l] + d->m_bq[l][i][1] * v_free[7 + 3 * l]
                 + d->m_bq[l][i][2] * v_free[8 + 3 * l];
        cx.p_b[i] = s + t;
    }
    for (int l = 0; l < LEGS; l++)
        for (int j = 0; j < 3; j++) {
            double s = 0.0, t = 0.0;
            for (int i = 0; i < 6; i++)
                s += d->m_bq[l][i][j] * v_free[i];
            for (int k = 0; k < 3; k++)
                t += d->m_qq[l][j][k] * v_free[6 + 3 * l + k];
            cx.p_q[3 * l + j] = s + t;
        }
    /* DART's friction rule (TorchHexapodSimulator._step): the step solved without friction
     * first; its normal impulses bound the friction of the step itself and are its warm start. */
    double v_b[6], v_q[NJ];
    if (o->dart_friction) {
        double frictionless[NJ], zero[LEGS] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0}, normals[LEGS];
        memcpy(frictionless, lam, sizeof frictionless);
        solve_passes(&cx, c, o, zero, 1, frictionless, v_b, v_q);
        for (int l = 0; l < LEGS; l++)
            lam[3 * l + 2] = normals[l] = frictionless[3 * l + 2];   /* the step's warm start */
        solve_passes(&cx, c, o, normals, 0, lam, v_b, v_q);
    } else {
        solve_passes(&cx, c, o, NULL, 0, lam, v_b, v_q);
    }
    /* Integration: r += v dt, R <- exp(w dt) R, q += qd dt. */
    for (int i = 0; i < 6; i++)
        v[i] = v_b[i];
    for (int j = 0; j < NJ; j++)
        v[6 + j] = v_q[j];
    for (int i = 0; i < 3; i++)
        pos[i] = pos[i] + v[3 + i] * dt;
    double w[3] = {v[0] * dt, v[1] * dt, v[2] * dt};
    double theta = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]), a, b;
    if (theta < 1e-8) {
        a = 1.0 - theta * theta / 6;
        b = 0.5 - theta * theta / 24;
    } else {
        a = sin(theta) / theta;
        b = (1.0 - cos(theta)) / (theta * theta);
    }
    double k[3][3] = {{0.0, -w[2], w[1]}, {w[2], 0.0, -w[0]}, {-w[1], w[0], 0.0}}, kk[3][3], e[3][3];
    matmul3((const double (*)[3])k, (const double (*)[3])k, kk);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            e[i][j] = ((i == j) ? 1.0 : 0.0) + a * k[i][j] + b * kk[i][j];
    matmul3((const double (*)[3])e, (const double (*)[3])rot, rot);
    for (int j = 0; j < NJ; j++)
        q[j] = q[j] + dt * v[6 + j];
}

/* ---- entry points ----------------------------------------------------------------------- */

int64_t hexapod_consts_size(void) { return C_SIZE; }
int64_t hexapod_options_size(void) { return O_SIZE; }
int64_t hexapod_state_size(void) { return STATE; }

/* Simulate `count` controllers over steps [start, end) of the schedule.
 * targets: (count, 100, 18) joint targets per controller sample; schedule: sample index per
 * step; state: (count, STATE) in and out, or NULL to start each controller at rest at
 * start_height with zero impulses; poses: (count, 7) final (x, y, z, yaw, roll, pitch, 0),
 * or NULL. Returns 0, or -1 for bad arguments. */
int64_t hexapod_simulate(int64_t count, const double *consts, const double *options, int64_t iterations,
                         int64_t passes, int64_t velocity_limit_rows, const double *targets,
                         const int64_t *schedule, int64_t samples, int64_t start, int64_t end, double *state,
                         double *poses)
{
    if (count < 0 || start < 0 || end < start || samples <= 0 || iterations < 0 || passes < 1)
        return -1;
    for (int64_t k = start; k < end; k++)
        if (schedule[k] < 0 || schedule[k] >= samples)
            return -1;
    Options o = {options[O_DT], options[O_FRICTION], options[O_ERP], options[O_MAX_ERV], options[O_SERVO_BOUND],
                 options[O_RELAXATION], iterations, passes, velocity_limit_rows, options[O_FRICTION_RULE] != 0.0,
                 (int64_t)options[O_PIVOTS]};
    for (int64_t b = 0; b < count; b++) {
        double rot[3][3], pos[3], q[NJ], v[NV], lam[NJ];
        if (state) {
            const double *s = state + STATE * b;
            memcpy(rot, s, sizeof rot);
            memcpy(pos, s + 9, sizeof pos);
            memcpy(q, s + 12, sizeof q);
            memcpy(v, s + 30, sizeof v);
            memcpy(lam, s + 54, sizeof lam);
        } else {
            for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++)
                    rot[i][j] = (i == j) ? 1.0 : 0.0;
            pos[0] = pos[1] = 0.0;
            pos[2] = options[O_START_HEIGHT];
            memset(q, 0, sizeof q);
            memset(v, 0, sizeof v);
            memset(lam, 0, sizeof lam);
        }
        const double *table = targets + (int64_t)samples * NJ * b;
        for (int64_t k = start; k < end; k++)
            step(consts, &o, table + NJ * schedule[k], rot, pos, q, v, lam);
        if (state) {
            double *s = state + STATE * b;
            memcpy(s, rot, sizeof rot);
            memcpy(s + 9, pos, sizeof pos);
            memcpy(s + 12, q, sizeof q);
            memcpy(s + 30, v, sizeof v);
            memcpy(s + 54, lam, sizeof lam);
        }
        if (poses) {
            double *p = poses + 7 * b;
            double r02 = rot[0][2] < -1.0 ? -1.0 : (rot[0][2] > 1.0 ? 1.0 : rot[0][2]);
            p[0] = pos[0];
            p[1] = pos[1];
            p[2] = pos[2];
            p[3] = atan2(-rot[0][1], rot[0][0]);
            p[4] = atan2(-rot[1][2], rot[2][2]);
            p[5] = asin(r02);
            p[6] = 0.0;
        }
    }
    return 0;
}
