/* The controller node's compiled 1 kHz path (hot_path: compiled; ibnlf_ros/nodes/rt.py).
 *
 * A pthread of the node's own process serves /joint_states -> step -> /effort_controller/
 * commands in C on rcl, on the rcl node that rclpy created (its handle): an rcl wait set on
 * the JointState subscription and a guard condition (wake / requests / stop), with a
 * timeout for the stale-state check. It never calls into Python and never takes the GIL.
 *
 * The law is engine.c's (#included below, not copied): ibnlf_step_one, which is the offline
 * engine's `step` for one robot. What Python hands over, it hands over without blocking a
 * sample: a new model (the IblfParams record, the NN layout, the adaptive arrays and the
 * supervisor settings) through one atomic pointer, references through a single-producer
 * single-consumer ring of trajectory pointers, reset / freeze / snapshot / activate /
 * deactivate as request bits. Python allocates every model and trajectory and frees it only
 * after this thread has handed it back (the retired ring). Every sample leaves a record in an
 * SPSC ring that Python drains at its own pace (state topics, diagnostics, after_step
 * reports); a full ring drops the record and counts the drop.
 *
 * Safety rows (docs/safety.md), as core/supervisor.py and the python path:
 *   bad JointState (lengths, duplicate or missing names, not finite) -> fault command
 *   `fault stamp=<ns>`; stale state (no JointState for state_timeout of steady time) ->
 *   fault command `fault`, once per outage; dt from header stamps; dt <= 0 or a jump beyond
 *   resync_after -> no adaptation step; the fault action zero_effort or hold_last, with
 *   the pending adaptation step discarded; x_ref outside the box -> `control step refused`.
 */

#include "engine.c"

#include <errno.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <time.h>

#include <rcl/rcl.h>
#include <rcl/error_handling.h>
#include <rcl/network_flow_endpoints.h>
#include <rosidl_runtime_c/string_functions.h>
#include <rosidl_runtime_c/primitives_sequence_functions.h>
#include <sensor_msgs/msg/joint_state.h>
#include <std_msgs/msg/float64_multi_array.h>
#include <std_msgs/msg/multi_array_dimension.h>

/* One model: what a parameter set (and the weights) is for the step. Mirrored by rt.py. */
typedef struct {
    IblfParams P;
    const RbfLayout *net;        /* NULL for the structured basis and the regressor */
    const StructuredLayout *lat; /* NULL for the RBF basis and the regressor */
    const u8 *same;
    double *E;
    double *W, *p_hat, *S_prev, *om_prev, *dp_prev; /* the adaptive state */
    u8 *active;
    double *snap_W, *snap_p;     /* ~/save_weights copies W and p_hat here */
    i64 nodes, s_row;
    double weight_initial;
    double p_hat_initial[3];
    double l1;
    double state_timeout;        /* [s] */
    double resync_after;         /* [s] */
    i64 hold_last;               /* fault_action hold_last (else zero_effort) */
    i64 gen;                     /* which parameter set this is */
} RtModel;

/* One trajectory of the reference (PointTrajectory's arrays). Mirrored by rt.py. */
typedef struct {
    i64 id;
    i64 start_ns;
    i64 start_now;               /* 1: start at "now" (a zero header stamp) */
    i64 npts;
    i64 degree;
    const double *t;             /* (npts,) */
    const double *x;             /* (npts, 3) */
    const double *v;             /* (npts, 3), zeros below the cubic */
    const double *a;             /* (npts, 3), zeros below the quintic */
    const double *h;             /* (npts - 1,) */
} RtTraj;

enum { K_STEP = 0, K_BAD_STATE = 1, K_STALE = 2, K_REFUSED = 3, K_STOPPED = 4 };
enum { F_HOLD = 1, F_NO_REFERENCE = 2 };
/* K_REFUSED codes: 1 the reference leaves the box, F_NO_REFERENCE, F_DOMAIN an input not
 * finite or beyond +-1e6 (the record then carries q, dq and the reference sampled) */
enum { F_DOMAIN = 3 };
/* bad JointState codes (info[0]) */
enum { B_LENGTHS = 1, B_DUPLICATE = 2, B_MISSING = 3, B_NOT_FINITE = 4 };

/* One sample's record for Python. Mirrored by rt.py. */
typedef struct {
    i64 kind, stamp_ns, now_ns, gen, flags, code;
    i64 step_ns;                  /* how long ibnlf_step_one took (steady clock) */
    double dt;
    double tau[3], xd[3], dxd[3], ddxd[3], q[3], dq[3];
    double info[6];
    OneStep d;
    /* a JointState refused for its names (B_DUPLICATE, B_MISSING): the names it had, each
     * ended by '\x1f'; a last '\x1e' when they did not all fit */
    char names[256];
} RtRecord;

#define RING 8192                 /* records: 8 s at 1 kHz */
#define REFS 256                  /* references waiting for the next sample */
#define SEGS 512                  /* trajectories in force or scheduled */
#define RETIRED 1024

enum { R_ACTIVATE = 1, R_DEACTIVATE = 2, R_RESET = 4, R_FREEZE = 8, R_THAW = 16,
       R_SNAPSHOT = 32, R_STOP = 64, R_CLEAR = 128 };

typedef struct {
    rcl_node_t *node;
    rcl_context_t *context;
    rcl_subscription_t sub;
    rcl_publisher_t pub;
    rcl_guard_condition_t guard;
    rcl_wait_set_t ws;
    int entities;                 /* which of the four exist (bits) */
    int lossless;                 /* lossless_outputs: a full record ring waits, not drops */
    atomic_llong ring_waits;      /* samples that waited for room in the ring (lossless) */
    pthread_t thread;
    int running;
    /* hand-over, Python -> C */
    _Atomic(RtModel *) pending_model;
    _Atomic unsigned requests;
    _Atomic unsigned done;        /* requests served (bits), Python clears them */
    RtTraj *_Atomic refs[REFS];
    _Atomic i64 refs_head, refs_tail;  /* Python writes head, C tail */
    /* C -> Python */
    RtRecord ring[RING];
    /* the C thread only: the names of the JointState fault() is recording, or NULL */
    const rosidl_runtime_c__String__Sequence *bad_names;
    _Atomic i64 ring_head, ring_tail;  /* C writes head, Python tail */
    _Atomic i64 dropped;
    _Atomic i64 retired[RETIRED];  /* ids of trajectories (>0) and models (<0) handed back */
    _Atomic i64 ret_head, ret_tail;
    _Atomic i64 ignored, taken, published, current_gen, errors;
    _Atomic i64 stepped;          /* commands that answered a state (Python's samples) */
    _Atomic i64 snap_stepped;     /* stepped when ~/save_weights' copy was taken */
    /* the x of the last sample stepped, for parameter checks (ibnlf_rt_last_x): a seqlock,
     * written by the C thread before its command goes out, odd while it writes */
    _Atomic i64 x_seq;
    _Atomic double x_last[3];
    pthread_mutex_t mu;
    pthread_cond_t cv;            /* requests served */
    char error[1100];
    /* the thread's own state */
    RtModel *model;
    int active, frozen;
    int have_prev, have_state_at, stale_active;
    i64 t_prev, state_at;
    int have_last_t;
    i64 last_t;
    RtTraj *seg[SEGS];
    i64 seg_start[SEGS];
    int nseg;
    RtTraj *early[SEGS];
    int nearly;
    RtTraj hold;                  /* the "hold x" trajectory (one point) */
    double hold_x[3], hold_t;
    double last_cmd[3];
    /* the configured joints and the cached index map */
    int njoints;
    char names[3][128];
    int index[3];
    int map_valid;
    size_t map_n;
    char map_names[16][128];
    sensor_msgs__msg__JointState msg;
    std_msgs__msg__Float64MultiArray cmd;
} Rt;

static i64 now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (i64)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void set_error(Rt *rt, const char *what)
{
    snprintf(rt->error, sizeof rt->error, "%s: %s", what, rcl_get_error_string().str);
    rcl_reset_error();
}

/* ---- reference (ReferenceManager and PointTrajectory.sample, one time) ---- */
static void traj_sample(const RtTraj *tr, double t, double *x, double *dx, double *ddx)
{
    if (tr->npts == 1) {
        for (int a = 0; a < 3; a++) {
            x[a] = tr->x[a];
            dx[a] = 0.0;
            ddx[a] = 0.0;
        }
        return;
    }
    const i64 n = tr->npts;
    double t0 = tr->t[0], tn = tr->t[n - 1];
    if (t < t0 || t > tn) {
        const double *p = t < t0 ? tr->x : tr->x + 3 * (n - 1);
        for (int a = 0; a < 3; a++) {
            x[a] = p[a];
            dx[a] = 0.0;
            ddx[a] = 0.0;
        }
        return;
    }
    /* bisect_right(t, t) - 1, clipped to [0, n - 2] */
    i64 lo = 0, hi = n;
    while (lo < hi) {
        i64 mid = (lo + hi) / 2;
        if (t < tr->t[mid])
            hi = mid;
        else
            lo = mid + 1;
    }
    i64 k = lo - 1;
    if (k < 0)
        k = 0;
    if (k > n - 2)
        k = n - 2;
    double h = tr->h[k];
    double s = (t - tr->t[k]) / h;
    const i64 deg = tr->degree;
    double sp[6], dsp[6], ddsp[6];
    for (i64 j = 0; j <= deg; j++)
        sp[j] = pow(s, (double)j);
    dsp[0] = 0.0;
    for (i64 j = 1; j <= deg; j++)
        dsp[j] = (double)j * sp[j - 1];
    ddsp[0] = 0.0;
    if (deg >= 1)
        ddsp[1] = 0.0;
    for (i64 j = 2; j <= deg; j++)
        ddsp[j] = (double)(j * (j - 1)) * sp[j - 2];
    /* the segment's power-basis coefficients from its points, as
     * PointTrajectory._segment_coef: c_j = sum_i H[i][j] d_i, d the Hermite data */
    static const double H5[6][6] = {{1, 0, 0, -10, 15, -6}, {0, 1, 0, -6, 8, -3},
                                    {0, 0, .5, -1.5, 1.5, -.5}, {0, 0, 0, 10, -15, 6},
                                    {0, 0, 0, -4, 7, -3}, {0, 0, 0, .5, -1, .5}};
    static const double H3[4][4] = {{1, 0, -3, 2}, {0, 1, -2, 1}, {0, 0, 3, -2},
                                    {0, 0, -1, 1}};
    static const double H1[2][2] = {{1, -1}, {0, 1}};
    double d[6][3], c[6 * 3];
    const double *x0 = tr->x + 3 * k, *x1 = x0 + 3;
    for (int a = 0; a < 3; a++) {
        if (deg == 5) {
            d[0][a] = x0[a];
            d[1][a] = tr->v[3 * k + a] * h;
            d[2][a] = tr->a[3 * k + a] * h * h;
            d[3][a] = x1[a];
            d[4][a] = tr->v[3 * k + 3 + a] * h;
            d[5][a] = tr->a[3 * k + 3 + a] * h * h;
        } else if (deg == 3) {
            d[0][a] = x0[a];
            d[1][a] = tr->v[3 * k + a] * h;
            d[2][a] = x1[a];
            d[3][a] = tr->v[3 * k + 3 + a] * h;
        } else {
            d[0][a] = x0[a];
            d[1][a] = x1[a];
        }
    }
    for (i64 j = 0; j <= deg; j++)
        for (int a = 0; a < 3; a++) {
            double acc = 0.0;
            for (i64 i = 0; i <= deg; i++)
                acc += (deg == 5 ? H5[i][j] : deg == 3 ? H3[i][j] : H1[i][j]) * d[i][a];
            c[j * 3 + a] = acc;
        }
    for (int a = 0; a < 3; a++) {
        double b0 = 0.0, b1 = 0.0, b2 = 0.0;
        for (i64 j = 0; j <= deg; j++) {
            b0 += sp[j] * c[j * 3 + a];
            b1 += dsp[j] * c[j * 3 + a];
            b2 += ddsp[j] * c[j * 3 + a];
        }
        x[a] = b0;
        dx[a] = b1 / h;
        ddx[a] = b2 / (h * h);
    }
}

static void retire(Rt *rt, i64 id)
{
    i64 h = atomic_load(&rt->ret_head), t = atomic_load(&rt->ret_tail);
    if (id == 0)
        return;                   /* the hold trajectory is ours */
    if (h - t >= RETIRED) {       /* Python has not drained: keep it alive (a leak, counted) */
        atomic_fetch_add(&rt->errors, 1);
        return;
    }
    atomic_store(&rt->retired[h % RETIRED], id);
    atomic_store(&rt->ret_head, h + 1);
}

static void ref_insert(Rt *rt, i64 start, RtTraj *tr)
{
    int m = 0;
    for (int i = 0; i < rt->nseg; i++) {
        if (rt->seg_start[i] < start) {
            rt->seg[m] = rt->seg[i];
            rt->seg_start[m] = rt->seg_start[i];
            m++;
        } else {
            retire(rt, rt->seg[i]->id);
        }
    }
    rt->nseg = m;
    if (rt->nseg == SEGS) {       /* Python keeps fewer alive than this; never reached */
        retire(rt, rt->seg[0]->id);
        memmove(rt->seg, rt->seg + 1, sizeof(rt->seg[0]) * (SEGS - 1));
        memmove(rt->seg_start, rt->seg_start + 1, sizeof(rt->seg_start[0]) * (SEGS - 1));
        rt->nseg--;
    }
    rt->seg[rt->nseg] = tr;
    rt->seg_start[rt->nseg] = start;
    rt->nseg++;
}

static void ref_add(Rt *rt, RtTraj *tr)
{
    if (!rt->have_last_t) {
        if (rt->nearly < SEGS)
            rt->early[rt->nearly++] = tr;
        else
            retire(rt, tr->id);
        return;
    }
    ref_insert(rt, tr->start_now ? rt->last_t : tr->start_ns, tr);
}

static int ref_sample(Rt *rt, i64 t_ns, double *x, double *dx, double *ddx)
{
    if (!rt->have_last_t) {
        for (int i = 0; i < rt->nearly; i++)
            ref_insert(rt, rt->early[i]->start_now ? t_ns : rt->early[i]->start_ns,
                       rt->early[i]);
        rt->nearly = 0;
    }
    rt->have_last_t = 1;
    rt->last_t = t_ns;
    if (rt->nseg == 0)
        return -1;
    int k = 0;
    for (int i = 0; i < rt->nseg; i++)
        if (rt->seg_start[i] <= t_ns)
            k = i;
    if (k > 0) {
        for (int i = 0; i < k; i++)
            retire(rt, rt->seg[i]->id);
        memmove(rt->seg, rt->seg + k, sizeof(rt->seg[0]) * (size_t)(rt->nseg - k));
        memmove(rt->seg_start, rt->seg_start + k, sizeof(rt->seg_start[0]) * (size_t)(rt->nseg - k));
        rt->nseg -= k;
    }
    traj_sample(rt->seg[0], (double)(t_ns - rt->seg_start[0]) * 1e-9, x, dx, ddx);
    return 0;
}

static void ref_clear(Rt *rt)
{
    for (int i = 0; i < rt->nseg; i++)
        retire(rt, rt->seg[i]->id);
    for (int i = 0; i < rt->nearly; i++)
        retire(rt, rt->early[i]->id);
    rt->nseg = rt->nearly = 0;
    rt->have_last_t = 0;
}

/* ---- output ---- */
/* A slot for the next record. Full ring: with lossless_outputs (a simulation: the state
 * topics are KEEP_ALL and must all reach the recorder) wait until the drain made room, so
 * the sample, and with it a lockstep plant, pauses instead of losing its record; else (a
 * real arm: the loop never waits for Python) drop and count. A stop request ends the
 * wait (the record is then dropped and counted). */
static RtRecord *record_slot(Rt *rt)
{
    i64 h = atomic_load_explicit(&rt->ring_head, memory_order_relaxed);
    i64 t = atomic_load_explicit(&rt->ring_tail, memory_order_acquire);
    if (h - t >= RING && rt->lossless) {
        atomic_fetch_add(&rt->ring_waits, 1);
        const struct timespec nap = {0, 200000};
        while (h - t >= RING && rt->running && !(atomic_load(&rt->requests) & R_STOP)) {
            nanosleep(&nap, NULL);
            t = atomic_load_explicit(&rt->ring_tail, memory_order_acquire);
        }
    }
    if (h - t >= RING) {
        atomic_fetch_add(&rt->dropped, 1);
        return NULL;
    }
    RtRecord *r = &rt->ring[h % RING];
    memset(r, 0, sizeof *r);
    return r;
}

static void record_push(Rt *rt)
{
    atomic_store_explicit(&rt->ring_head, atomic_load(&rt->ring_head) + 1,
                          memory_order_release);
}

static void publish(Rt *rt, const double *tau, const char *label)
{
    for (int j = 0; j < rt->njoints; j++)
        rt->cmd.data.data[j] = tau[j];
    rosidl_runtime_c__String__assign(&rt->cmd.layout.dim.data[0].label, label);
    if (rcl_publish(&rt->pub, &rt->cmd, NULL) != RCL_RET_OK) {
        atomic_fetch_add(&rt->errors, 1);
        rcl_reset_error();
    } else {
        atomic_fetch_add(&rt->published, 1);
    }
}

/* the fault action: zero (or the last) effort, marked as a fault; nothing integrates across */
static void fault_in(Rt *rt, int kind, i64 stamp, int has_stamp, i64 code,
                     const double *info, i64 t_now, const double *const *in);

static void fault(Rt *rt, int kind, i64 stamp, int has_stamp, i64 code, const double *info,
                  i64 t_now)
{
    fault_in(rt, kind, stamp, has_stamp, code, info, t_now, NULL);
}

/* fault, with the step's inputs (q, dq, x_d, dx_d, ddx_d) in the record when in != NULL */
static void fault_in(Rt *rt, int kind, i64 stamp, int has_stamp, i64 code,
                     const double *info, i64 t_now, const double *const *in)
{
    RtModel *m = rt->model;
    double tau[3] = {0.0, 0.0, 0.0};
    if (m != NULL) {
        m->active[0] = 0;
        if (m->hold_last)
            memcpy(tau, rt->last_cmd, sizeof tau);
    }
    char label[64];
    if (has_stamp)
        snprintf(label, sizeof label, "fault stamp=%lld", (long long)stamp);
    else
        snprintf(label, sizeof label, "fault");
    if (rt->active) {
        memcpy(rt->last_cmd, tau, sizeof tau);
        publish(rt, tau, label);
    }
    RtRecord *r = record_slot(rt);
    if (r != NULL) {
        r->kind = kind;
        r->stamp_ns = has_stamp ? stamp : -1;
        r->now_ns = t_now;
        r->gen = m != NULL ? m->gen : 0;
        r->code = code;
        memcpy(r->tau, tau, sizeof tau);
        if (info != NULL)
            memcpy(r->info, info, sizeof r->info);
        if (rt->bad_names != NULL) {
            const rosidl_runtime_c__String__Sequence *ns = rt->bad_names;
            size_t at = 0;
            for (size_t i = 0; i < ns->size; i++) {
                size_t len = ns->data[i].size;
                if (at + len + 2 > sizeof r->names) {
                    r->names[at++] = '\x1e';
                    break;
                }
                memcpy(r->names + at, ns->data[i].data, len);
                at += len;
                r->names[at++] = '\x1f';
            }
        }
        if (in != NULL) {
            memcpy(r->q, in[0], sizeof r->q);
            memcpy(r->dq, in[1], sizeof r->dq);
            memcpy(r->xd, in[2], sizeof r->xd);
            memcpy(r->dxd, in[3], sizeof r->dxd);
            memcpy(r->ddxd, in[4], sizeof r->ddxd);
        }
        record_push(rt);
    }
}

/* ---- requests and hand-over, between samples ---- */
static void pick_up(Rt *rt)
{
    RtModel *m = atomic_exchange(&rt->pending_model, NULL);
    if (m != NULL) {
        if (rt->model != NULL)
            retire(rt, -rt->model->gen);
        rt->model = m;
        atomic_store(&rt->current_gen, m->gen);
    }
    unsigned req = atomic_exchange(&rt->requests, 0u);
    unsigned served = 0;
    m = rt->model;
    if (req & R_ACTIVATE) {
        rt->have_prev = rt->have_state_at = rt->stale_active = 0;
        for (int j = 0; j < 3; j++)
            rt->last_cmd[j] = 0.0;
        rt->active = 1;
        served |= R_ACTIVATE;
    }
    if (req & R_RESET && m != NULL) {
        for (i64 k = 0; k < 3 * m->nodes; k++)
            m->W[k] = m->weight_initial;
        for (int a = 0; a < 3; a++) {
            m->p_hat[a] = m->p_hat_initial[a];
            m->om_prev[a] = 0.0;
            m->dp_prev[a] = 0.0;
        }
        for (i64 k = 0; k < m->s_row; k++)
            m->S_prev[k] = 0.0;
        m->active[0] = 0;
    }
    if (req & (R_RESET | R_FREEZE | R_THAW))
        served |= req & (R_RESET | R_FREEZE | R_THAW);
    if (req & R_FREEZE)
        rt->frozen = 1;
    if (req & R_THAW)
        rt->frozen = 0;
    if (req & R_SNAPSHOT) {
        if (m != NULL) {
            memcpy(m->snap_W, m->W, sizeof(double) * 3 * (size_t)m->nodes);
            memcpy(m->snap_p, m->p_hat, sizeof(double) * 3);
        }
        atomic_store(&rt->snap_stepped, atomic_load(&rt->stepped));
        served |= R_SNAPSHOT;
    }
    if (req & R_DEACTIVATE) {
        double zero[3] = {0.0, 0.0, 0.0};
        if (rt->active)
            publish(rt, zero, "joints");
        memcpy(rt->last_cmd, zero, sizeof zero);
        rt->active = 0;
        served |= R_DEACTIVATE;
    }
    if (req & R_CLEAR) {          /* configure / cleanup: a new ReferenceManager */
        ref_clear(rt);
        served |= R_CLEAR;
    }
    if (req & R_STOP)
        served |= R_STOP;
    if (served) {
        pthread_mutex_lock(&rt->mu);
        atomic_fetch_or(&rt->done, served);
        pthread_cond_broadcast(&rt->cv);
        pthread_mutex_unlock(&rt->mu);
    }
    if (req & R_STOP)
        rt->running = 0;
}

static void pick_up_refs(Rt *rt)
{
    i64 t = atomic_load(&rt->refs_tail), h = atomic_load_explicit(&rt->refs_head,
                                                                 memory_order_acquire);
    for (; t < h; t++)
        ref_add(rt, atomic_load(&rt->refs[t % REFS]));
    atomic_store_explicit(&rt->refs_tail, t, memory_order_release);
}

/* ---- one JointState ---- */
static int names_equal(const rosidl_runtime_c__String__Sequence *s, Rt *rt)
{
    if (!rt->map_valid || s->size != rt->map_n)
        return 0;
    for (size_t i = 0; i < s->size; i++)
        if (strncmp(s->data[i].data, rt->map_names[i], 128) != 0)
            return 0;
    return 1;
}

static int match_names(Rt *rt, const sensor_msgs__msg__JointState *msg, double *info)
{
    const rosidl_runtime_c__String__Sequence *s = &msg->name;
    if (names_equal(s, rt))
        return 0;
    rt->map_valid = 0;
    for (size_t i = 0; i < s->size; i++)
        for (size_t k = i + 1; k < s->size; k++)
            if (strcmp(s->data[i].data, s->data[k].data) == 0) {
                info[0] = (double)i;
                info[1] = (double)k;
                return B_DUPLICATE;
            }
    int missing = 0;
    for (int j = 0; j < rt->njoints; j++) {
        rt->index[j] = -1;
        for (size_t i = 0; i < s->size; i++)
            if (strcmp(s->data[i].data, rt->names[j]) == 0)
                rt->index[j] = (int)i;
        if (rt->index[j] < 0)
            missing |= 1 << j;
    }
    if (missing) {
        info[0] = (double)missing;
        info[1] = (double)s->size;
        return B_MISSING;
    }
    if (s->size <= 16) {          /* cache the map for these names */
        int fits = 1;
        for (size_t i = 0; i < s->size; i++)
            if (strlen(s->data[i].data) >= 128)
                fits = 0;
        if (fits) {
            for (size_t i = 0; i < s->size; i++)
                strcpy(rt->map_names[i], s->data[i].data);
            rt->map_n = s->size;
            rt->map_valid = 1;
        }
    }
    return 0;
}

static void on_state(Rt *rt, const sensor_msgs__msg__JointState *msg)
{
    i64 t_now = now_ns();
    RtModel *m = rt->model;
    if (!rt->active || m == NULL) {
        atomic_fetch_add(&rt->ignored, 1);
        return;
    }
    i64 stamp = (i64)msg->header.stamp.sec * 1000000000LL + (i64)msg->header.stamp.nanosec;
    double info[6] = {0};
    int bad = 0;
    size_t n = msg->name.size;
    if (msg->position.size != n || msg->velocity.size != n) {
        bad = B_LENGTHS;
        info[0] = (double)n;
        info[1] = (double)msg->position.size;
        info[2] = (double)msg->velocity.size;
    } else {
        bad = match_names(rt, msg, info);
    }
    double q[3], dq[3];
    if (!bad) {
        for (int j = 0; j < 3; j++) {
            q[j] = msg->position.data[rt->index[j]];
            dq[j] = msg->velocity.data[rt->index[j]];
        }
        for (int j = 0; j < 3; j++)
            if (!isfinite(q[j]) || !isfinite(dq[j]))
                bad = B_NOT_FINITE;
        if (bad)
            for (int j = 0; j < 3; j++) {
                info[j] = q[j];
                info[3 + j] = dq[j];
            }
    }
    if (bad) {
        rt->state_at = t_now;
        rt->have_state_at = 1;
        rt->bad_names = (bad == B_DUPLICATE || bad == B_MISSING) ? &msg->name : NULL;
        fault(rt, K_BAD_STATE, stamp, 1, bad, info, t_now);
        rt->bad_names = NULL;
        return;
    }
    /* Supervisor.on_state: dt from the stamps */
    rt->state_at = t_now;
    rt->have_state_at = 1;
    rt->stale_active = 0;
    double dt = 0.0;
    if (!rt->have_prev) {
        rt->t_prev = stamp;
        rt->have_prev = 1;
    } else {
        dt = (double)(stamp - rt->t_prev) * 1e-9;
        double lim = m->resync_after;
        if (dt > lim || dt < -lim) {
            rt->t_prev = stamp;
            dt = 0.0;
        } else if (dt <= 0.0) {
            dt = 0.0;
        } else {
            rt->t_prev = stamp;
        }
    }
    pick_up_refs(rt);
    i64 flags = 0;
    double xd[3], dxd[3], ddxd[3];
    if (rt->nseg == 0 && rt->nearly == 0) {
        double x[3], J[3][3];
        fk_jac(q, m->l1, x, J);
        int inside = 1;
        for (int a = 0; a < 3; a++)
            if (!(fabs(x[a]) < m->P.kc[a]))
                inside = 0;
        if (inside) {
            memcpy(rt->hold_x, x, sizeof x);
            rt->hold_t = 0.0;
            rt->hold = (RtTraj){0, stamp, 0, 1, 1, &rt->hold_t, rt->hold_x, NULL, NULL};
            ref_insert(rt, stamp, &rt->hold);
            flags |= F_HOLD;
        }
    }
    if (ref_sample(rt, stamp, xd, dxd, ddxd) != 0) {
        fault(rt, K_REFUSED, stamp, 1, F_NO_REFERENCE, NULL, t_now);
        return;
    }
    double tau[3];
    RtRecord *r = record_slot(rt);
    OneStep local, *d = r != NULL ? &r->d : &local;
    i64 t_step = now_ns();
    int rc = ibnlf_step_one(q, dq, xd, dxd, ddxd, dt, rt->frozen, m->W, m->p_hat, m->S_prev,
                            m->om_prev, m->dp_prev, m->active, &m->P, m->net, m->lat, m->same,
                            m->l1, m->E, tau, d);
    if (rc != 0) {
        double inf[6] = {xd[0], xd[1], xd[2], 0, 0, 0};
        /* rc 2 (engine.c: an input beyond +-1e6 or not finite) is not F_NO_REFERENCE */
        const double *in[5] = {q, dq, xd, dxd, ddxd};
        fault_in(rt, K_REFUSED, stamp, 1, rc == 2 ? F_DOMAIN : rc, inf, t_now, in);
        return;
    }
    t_step = now_ns() - t_step;
    char label[48];
    snprintf(label, sizeof label, "stamp=%lld", (long long)stamp);
    memcpy(rt->last_cmd, tau, sizeof tau);
    {   /* before the command: whoever has the command can check a kc against its x */
        i64 sq = atomic_load_explicit(&rt->x_seq, memory_order_relaxed);
        atomic_store_explicit(&rt->x_seq, sq + 1, memory_order_relaxed);
        atomic_thread_fence(memory_order_release);
        for (int a = 0; a < 3; a++)
            atomic_store_explicit(&rt->x_last[a], d->x[a], memory_order_relaxed);
        atomic_store_explicit(&rt->x_seq, sq + 2, memory_order_release);
    }
    publish(rt, tau, label);
    atomic_fetch_add(&rt->stepped, 1);
    if (r != NULL) {
        r->kind = K_STEP;
        r->stamp_ns = stamp;
        r->now_ns = t_now;
        r->gen = m->gen;
        r->flags = flags;
        r->step_ns = t_step;
        r->dt = dt;
        for (int a = 0; a < 3; a++) {
            r->tau[a] = tau[a];
            r->xd[a] = xd[a];
            r->dxd[a] = dxd[a];
            r->ddxd[a] = ddxd[a];
            r->q[a] = q[a];
            r->dq[a] = dq[a];
        }
        record_push(rt);
    }
}

static void check_stale(Rt *rt)
{
    RtModel *m = rt->model;
    if (!rt->active || m == NULL || !rt->have_state_at || rt->stale_active)
        return;
    i64 t_now = now_ns();
    double age = (double)(t_now - rt->state_at) * 1e-9;
    if (age <= m->state_timeout)
        return;
    rt->stale_active = 1;
    double info[6] = {age, 0, 0, 0, 0, 0};
    fault(rt, K_STALE, 0, 0, 0, info, t_now);
}

static void *run(void *arg)
{
    Rt *rt = arg;
    while (rt->running) {
        pick_up(rt);
        if (!rt->running)
            break;
        RtModel *m = rt->model;
        double timeout = m != NULL ? m->state_timeout / 4.0 : 0.02;
        if (timeout > 0.02)
            timeout = 0.02;
        if (rcl_wait_set_clear(&rt->ws) != RCL_RET_OK ||
            rcl_wait_set_add_subscription(&rt->ws, &rt->sub, NULL) != RCL_RET_OK ||
            rcl_wait_set_add_guard_condition(&rt->ws, &rt->guard, NULL) != RCL_RET_OK) {
            set_error(rt, "rcl_wait_set_add");
            atomic_fetch_add(&rt->errors, 1);
            break;
        }
        rcl_ret_t ret = rcl_wait(&rt->ws, (int64_t)(timeout * 1e9));
        if (ret != RCL_RET_OK && ret != RCL_RET_TIMEOUT) {
            set_error(rt, "rcl_wait");
            atomic_fetch_add(&rt->errors, 1);
            break;
        }
        if (ret == RCL_RET_OK && rt->ws.subscriptions[0] != NULL) {
            for (;;) {
                rmw_message_info_t info;
                rcl_ret_t tr = rcl_take(&rt->sub, &rt->msg, &info, NULL);
                if (tr == RCL_RET_SUBSCRIPTION_TAKE_FAILED)
                    break;
                if (tr != RCL_RET_OK) {
                    rcl_reset_error();
                    atomic_fetch_add(&rt->errors, 1);
                    break;
                }
                atomic_fetch_add(&rt->taken, 1);
                pick_up(rt);      /* a hand-over that came meanwhile applies to this sample */
                on_state(rt, &rt->msg);
            }
        }
        check_stale(rt);
    }
    /* stopping: whoever waits for a request is answered */
    pthread_mutex_lock(&rt->mu);
    atomic_fetch_or(&rt->done, ~0u);
    pthread_cond_broadcast(&rt->cv);
    pthread_mutex_unlock(&rt->mu);
    rt->running = 0;
    return NULL;
}

/* ---- the Python interface (rt.py) ---- */
size_t ibnlf_rt_sizes(i64 which)
{
    switch (which) {
    case 0: return sizeof(RtModel);
    case 1: return sizeof(RtTraj);
    case 2: return sizeof(RtRecord);
    case 3: return offsetof(RtRecord, d);
    case 4: return offsetof(RtModel, gen);
    default: return 0;
    }
}

const char *ibnlf_rt_error(Rt *rt) { return rt->error; }

static void destroy_entities(Rt *rt)
{
    if (rt->entities & 8)
        if (rcl_wait_set_fini(&rt->ws) != RCL_RET_OK) {}
    if (rt->entities & 4)
        if (rcl_guard_condition_fini(&rt->guard) != RCL_RET_OK) {}
    if (rt->entities & 2)
        if (rcl_publisher_fini(&rt->pub, rt->node) != RCL_RET_OK) {}
    if (rt->entities & 1)
        if (rcl_subscription_fini(&rt->sub, rt->node) != RCL_RET_OK) {}
    rcl_reset_error();
    rt->entities = 0;
}

/* The hot path on the rcl node `node` of context `context` (rclpy's handles), for the
 * joints `names` (3) in command order; lossless: KEEP_ALL for the command, else KEEP_LAST
 * `depth`. NULL with `error` filled when rcl refuses. */
Rt *ibnlf_rt_create(void *node, void *context, const char *const *names, i64 njoints,
                    i64 lossless, i64 depth, char *error, size_t error_size)
{
    if (njoints != 3) {
        snprintf(error, error_size, "the compiled hot path commands 3 joints, got %lld",
                 (long long)njoints);
        return NULL;
    }
    Rt *rt = calloc(1, sizeof *rt);
    if (rt == NULL) {
        snprintf(error, error_size, "out of memory");
        return NULL;
    }
    /* fault every page in now: calloc's pages are mapped on first touch, and the record ring
     * (RING x 760 bytes, 6 MB) was first touched as it filled, 8 s into the run: first-touch
     * page faults in the 1 kHz thread, and 3 MB of RSS that appeared in whatever phase the
     * ring first wrapped in (the blackout's reference phase, performance.md) */
    touch_pages(rt, sizeof *rt);
    rt->node = node;
    rt->context = context;
    rt->njoints = (int)njoints;
    for (int j = 0; j < 3; j++)
        snprintf(rt->names[j], sizeof rt->names[j], "%s", names[j]);
    pthread_mutex_init(&rt->mu, NULL);
    pthread_cond_init(&rt->cv, NULL);
    rcl_allocator_t alloc = rcl_get_default_allocator();
    rt->sub = rcl_get_zero_initialized_subscription();
    rcl_subscription_options_t so = rcl_subscription_get_default_options();
    so.qos = rmw_qos_profile_default;          /* rclpy's depth 10: KEEP_LAST 10, reliable */
    /* a network flow of its own (Fast DDS: its own port and receive thread): on the node's
     * shared one, a state waited behind the fragments of an 18 MB reference, 6-13 ms
     * (performance.md, the reference phase); a middleware without it ignores the request */
    so.rmw_subscription_options.require_unique_network_flow_endpoints =
        RMW_UNIQUE_NETWORK_FLOW_ENDPOINTS_OPTIONALLY_REQUIRED;
    if (rcl_subscription_init(&rt->sub, rt->node,
                              ROSIDL_GET_MSG_TYPE_SUPPORT(sensor_msgs, msg, JointState),
                              "/joint_states", &so) != RCL_RET_OK) {
        set_error(rt, "rcl_subscription_init /joint_states");
        goto fail;
    }
    rt->entities |= 1;
    rt->pub = rcl_get_zero_initialized_publisher();
    rcl_publisher_options_t po = rcl_publisher_get_default_options();
    po.qos = rmw_qos_profile_default;
    rt->lossless = lossless != 0;
    if (lossless) {
        po.qos.history = RMW_QOS_POLICY_HISTORY_KEEP_ALL;
    } else {
        po.qos.history = RMW_QOS_POLICY_HISTORY_KEEP_LAST;
        po.qos.depth = (size_t)depth;
    }
    if (rcl_publisher_init(&rt->pub, rt->node,
                           ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, Float64MultiArray),
                           "/effort_controller/commands", &po) != RCL_RET_OK) {
        set_error(rt, "rcl_publisher_init /effort_controller/commands");
        goto fail;
    }
    rt->entities |= 2;
    rt->guard = rcl_get_zero_initialized_guard_condition();
    if (rcl_guard_condition_init(&rt->guard, rt->context,
                                 rcl_guard_condition_get_default_options()) != RCL_RET_OK) {
        set_error(rt, "rcl_guard_condition_init");
        goto fail;
    }
    rt->entities |= 4;
    rt->ws = rcl_get_zero_initialized_wait_set();
    if (rcl_wait_set_init(&rt->ws, 1, 1, 0, 0, 0, 0, rt->context, alloc) != RCL_RET_OK) {
        set_error(rt, "rcl_wait_set_init");
        goto fail;
    }
    rt->entities |= 8;
    if (!sensor_msgs__msg__JointState__init(&rt->msg) ||
        !std_msgs__msg__Float64MultiArray__init(&rt->cmd) ||
        !std_msgs__msg__MultiArrayDimension__Sequence__init(&rt->cmd.layout.dim, 1) ||
        !rosidl_runtime_c__double__Sequence__init(&rt->cmd.data, (size_t)njoints)) {
        snprintf(rt->error, sizeof rt->error, "cannot allocate the messages");
        goto fail;
    }
    rt->cmd.layout.dim.data[0].size = (uint32_t)njoints;
    rt->cmd.layout.dim.data[0].stride = (uint32_t)njoints;
    return rt;
fail:
    snprintf(error, error_size, "%s", rt->error);
    destroy_entities(rt);
    free(rt);
    return NULL;
}

int ibnlf_rt_start(Rt *rt)
{
    rt->running = 1;
    if (pthread_create(&rt->thread, NULL, run, rt) != 0) {
        rt->running = 0;
        return -1;
    }
    return 0;
}

void ibnlf_rt_wake(Rt *rt)
{
    if (rt->entities & 4)
        if (rcl_trigger_guard_condition(&rt->guard) != RCL_RET_OK) {}
    rcl_reset_error();
}

/* Python -> C: a new model (taken at the next sample; the one in use comes back retired).
 * Returns the gen of a pending model this one replaced before it was ever used (0: none):
 * the caller frees that one itself (the retired ring has one producer, this thread). */
i64 ibnlf_rt_set_model(Rt *rt, RtModel *m)
{
    RtModel *old = atomic_exchange(&rt->pending_model, m);
    ibnlf_rt_wake(rt);
    return old != NULL ? old->gen : 0;
}

/* Python -> C: a trajectory for the next sample; 0, or -1 when REFS are waiting already */
int ibnlf_rt_add_reference(Rt *rt, RtTraj *tr)
{
    i64 h = atomic_load(&rt->refs_head), t = atomic_load_explicit(&rt->refs_tail,
                                                                 memory_order_acquire);
    if (h - t >= REFS)
        return -1;
    atomic_store(&rt->refs[h % REFS], tr);
    atomic_store_explicit(&rt->refs_head, h + 1, memory_order_release);
    return 0;
}

/* Python -> C: request bits; with wait_s > 0, wait that long for them to be served (the
 * GIL is released by ctypes meanwhile). 1 served, 0 timed out. */
int ibnlf_rt_request(Rt *rt, unsigned req, double wait_s)
{
    atomic_fetch_and(&rt->done, ~req);
    /* the latest of freeze / thaw wins, as the python path's inbox */
    if (req & R_FREEZE)
        atomic_fetch_and(&rt->requests, ~(unsigned)R_THAW);
    if (req & R_THAW)
        atomic_fetch_and(&rt->requests, ~(unsigned)R_FREEZE);
    atomic_fetch_or(&rt->requests, req);
    ibnlf_rt_wake(rt);
    if (wait_s <= 0.0)
        return 1;
    struct timespec until;
    clock_gettime(CLOCK_REALTIME, &until);
    i64 ns = until.tv_nsec + (i64)(wait_s * 1e9);
    until.tv_sec += ns / 1000000000LL;
    until.tv_nsec = ns % 1000000000LL;
    int ok = 1;
    pthread_mutex_lock(&rt->mu);
    while ((atomic_load(&rt->done) & req) != req) {
        if (pthread_cond_timedwait(&rt->cv, &rt->mu, &until) == ETIMEDOUT) {
            ok = (atomic_load(&rt->done) & req) == req;
            break;
        }
    }
    pthread_mutex_unlock(&rt->mu);
    return ok;
}

/* The x of the last sample stepped into out[3]: 1, or 0 before the first. Any thread; it
 * never blocks the C thread (it retries while a write is under way). */
int ibnlf_rt_last_x(Rt *rt, double *out)
{
    for (;;) {
        i64 s1 = atomic_load_explicit(&rt->x_seq, memory_order_acquire);
        if (s1 & 1)
            continue;
        for (int a = 0; a < 3; a++)
            out[a] = atomic_load_explicit(&rt->x_last[a], memory_order_relaxed);
        atomic_thread_fence(memory_order_acquire);
        if (atomic_load_explicit(&rt->x_seq, memory_order_relaxed) == s1)
            return s1 != 0;
    }
}

/* The transport ports of a subscription's network flow endpoints, up to max into ports;
 * how many there are, or -1. ``sub``: the state subscription (ibnlf_rt_state_sub) or any
 * other of the process, e.g. rclpy's (its handle's pointer): test_rt_flow checks that the
 * state's flow is its own. */
const rcl_subscription_t *ibnlf_rt_state_sub(Rt *rt)
{
    return &rt->sub;
}

int ibnlf_rt_sub_ports(const rcl_subscription_t *sub, int *ports, int max)
{
    rcutils_allocator_t alloc = rcutils_get_default_allocator();
    rcl_network_flow_endpoint_array_t flows = rcl_get_zero_initialized_network_flow_endpoint_array();
    if (rcl_subscription_get_network_flow_endpoints(sub, &alloc, &flows) != RCL_RET_OK) {
        rcl_reset_error();
        return -1;
    }
    int n = (int)flows.size;
    for (int i = 0; i < n && i < max; i++)
        ports[i] = flows.network_flow_endpoint[i].transport_port;
    (void)rcl_network_flow_endpoint_array_fini(&flows);
    return n;
}

/* C -> Python: up to max records into out; how many */
i64 ibnlf_rt_drain(Rt *rt, RtRecord *out, i64 max)
{
    i64 t = atomic_load_explicit(&rt->ring_tail, memory_order_relaxed);
    i64 h = atomic_load_explicit(&rt->ring_head, memory_order_acquire);
    i64 n = 0;
    for (; t < h && n < max; t++, n++)
        out[n] = rt->ring[t % RING];
    atomic_store_explicit(&rt->ring_tail, t, memory_order_release);
    return n;
}

/* C -> Python: up to max retired ids (trajectories > 0, models -gen) */
i64 ibnlf_rt_retired(Rt *rt, i64 *out, i64 max)
{
    i64 t = atomic_load(&rt->ret_tail), h = atomic_load(&rt->ret_head), n = 0;
    for (; t < h && n < max; t++, n++)
        out[n] = atomic_load(&rt->retired[t % RETIRED]);
    atomic_store(&rt->ret_tail, t);
    return n;
}

/* counters: 0 dropped records, 1 ignored states, 2 taken, 3 published, 4 current model gen,
 * 8 commands that answered a state, 9 that count when ~/save_weights' copy was taken,
 * 10 samples that waited for room in the record ring (lossless_outputs),
 * 5 errors, 6 running, 7 the command's matched subscriptions */
i64 ibnlf_rt_counter(Rt *rt, i64 which)
{
    switch (which) {
    case 0: return atomic_load(&rt->dropped);
    case 1: return atomic_load(&rt->ignored);
    case 2: return atomic_load(&rt->taken);
    case 3: return atomic_load(&rt->published);
    case 4: return atomic_load(&rt->current_gen);
    case 5: return atomic_load(&rt->errors);
    case 6: return rt->running;
    case 8: return atomic_load(&rt->stepped);
    case 9: return atomic_load(&rt->snap_stepped);
    case 10: return atomic_load(&rt->ring_waits);
    case 7: {
        size_t n = 0;
        if (rcl_publisher_get_subscription_count(&rt->pub, &n) != RCL_RET_OK) {
            rcl_reset_error();
            return -1;
        }
        return (i64)n;
    }
    default: return -1;
    }
}

/* Ask the thread to stop, join it. Safe to call twice. */
void ibnlf_rt_stop(Rt *rt)
{
    if (rt->running) {
        atomic_fetch_or(&rt->requests, (unsigned)R_STOP);
        ibnlf_rt_wake(rt);
        pthread_join(rt->thread, NULL);
    }
}

/* Publish a zero effort from the calling thread: for a stop when the thread is not running */
void ibnlf_rt_publish_zero(Rt *rt)
{
    double zero[3] = {0.0, 0.0, 0.0};
    if (!rt->running && (rt->entities & 2))
        publish(rt, zero, "joints");
}

/* Wait up to timeout_s for every reliable reader to acknowledge the commands: 1 all acked */
int ibnlf_rt_wait_acked(Rt *rt, double timeout_s)
{
    if (!(rt->entities & 2))
        return 1;
    rcl_ret_t r = rcl_publisher_wait_for_all_acked(&rt->pub, (int64_t)(timeout_s * 1e9));
    rcl_reset_error();
    return r == RCL_RET_OK;
}

/* The reference schedule without rcl, for test/unit/test_rt_reference.py: a bare state
 * (ibnlf_rt_offline), trajectories handed over as to the thread (ibnlf_rt_add_reference),
 * and the sample at t_ns the thread takes (the hand-over picked up first): out = x, dx, ddx.
 * Returns 0, or -1 when there is no reference. */
Rt *ibnlf_rt_offline(void)
{
    Rt *rt = calloc(1, sizeof *rt);
    if (rt != NULL) {
        pthread_mutex_init(&rt->mu, NULL);
        pthread_cond_init(&rt->cv, NULL);
    }
    return rt;
}

int ibnlf_rt_sample_reference(Rt *rt, i64 t_ns, double *out)
{
    pick_up_refs(rt);
    return ref_sample(rt, t_ns, out, out + 3, out + 6);
}

/* benchmarks/bench.py: the steady-clock time of each of n steps of model m on the states
 * q, dq (n, 3) towards x_d (3,) at rest, into out_ns (n,) */
void ibnlf_rt_time_steps(RtModel *m, i64 n, const double *q, const double *dq,
                         const double *xd, double dt, double *out_ns)
{
    const double zero[3] = {0.0, 0.0, 0.0};
    for (i64 k = 0; k < n; k++) {
        double tau[3];
        OneStep o;
        i64 t0 = now_ns();
        (void)ibnlf_step_one(q + 3 * k, dq + 3 * k, xd, zero, zero, dt, 0, m->W, m->p_hat,
                             m->S_prev, m->om_prev, m->dp_prev, m->active, &m->P, m->net,
                             m->lat, m->same, m->l1, m->E, tau, &o);
        out_ns[k] = (double)(now_ns() - t0);
    }
}

/* test/unit/nodes/test_rt_ring.py: one sample's record stamped stamp_ns, written as the
 * thread writes one (record_slot, record_push): 1 stored, 0 dropped (the ring was full) */
int ibnlf_rt_push_record(Rt *rt, i64 stamp_ns)
{
    RtRecord *r = record_slot(rt);
    if (r == NULL)
        return 0;
    r->kind = K_STEP;
    r->stamp_ns = stamp_ns;
    record_push(rt);
    return 1;
}

/* Tests: the ring as the thread of a node with lossless_outputs (lossless) sees it while it
 * runs (running); running 0 is the thread's end, which ends a wait for room. */
void ibnlf_rt_offline_set(Rt *rt, int lossless, int running)
{
    rt->lossless = lossless != 0;
    rt->running = running != 0;
}

void ibnlf_rt_offline_free(Rt *rt)
{
    free(rt);
}

/* Stop, then destroy the rcl entities (before the node is destroyed) and free. */
void ibnlf_rt_destroy(Rt *rt)
{
    if (rt == NULL)
        return;
    ibnlf_rt_stop(rt);
    destroy_entities(rt);
    sensor_msgs__msg__JointState__fini(&rt->msg);
    std_msgs__msg__Float64MultiArray__fini(&rt->cmd);
    pthread_mutex_destroy(&rt->mu);
    pthread_cond_destroy(&rt->cv);
    free(rt);
}
