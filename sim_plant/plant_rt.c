/* The simulated plant's compiled 1 kHz tick (plant hot_path: compiled; sim_plant/compiled.py).
 *
 * A pthread of the plant node's own process owns the plant's fast topics on the rcl node that
 * rclpy created (its handle): it takes /effort_controller/commands (std_msgs/Float64MultiArray)
 * and publishes /joint_states (sensor_msgs/JointState: names, position, velocity, effort = the
 * applied torque), /clock (rosgraph_msgs/Clock) and ~/end_effector (geometry_msgs/PointStamped)
 * with the python plant's QoS: KEEP_ALL reliable in lockstep (hotpath.LOSSLESS_QOS),
 * KEEP_LAST 100 reliable in realtime (hotpath.HIGH_RATE_DEPTH); the commands KEEP_LAST 10.
 * It never calls into Python and never takes the GIL.
 *
 * The arm is engine.c's (#included below, not copied): `rk4` and `accel` are the offline C
 * engine's RRP arm, which test/integration/test_c_engine.py holds to integrator.rk4_hold;
 * `arm_advance` is SimulatedArm.advance on top (effort clip, disturbance from
 * disturbance_start, the payload step at payload_step_time, the divergence check of
 * integrator.check_state). test/unit/sim_plant/test_plant_rt.py holds it to SimulatedArm to
 * 1e-9 (ibnlf_plant_steps).
 *
 * The loop is PlantNode's (sim_plant/plant_node.py), rule by rule:
 *   lockstep: publish the state at t_k; only a command whose label is `stamp=<ns>` of that
 *     state (conversions.command_stamp, parsed as Python's int() parses) is integrated; bad
 *     (length, non-finite), fault (`fault...`), foreign (no stamp) and stale answers are
 *     counted and never integrated; no answer within command_timeout of steady time: a
 *     timeout, the state sent again; the injections drop_state_every, drop_command_every and
 *     state_delay as the python plant does them.
 *   realtime: an absolute clock_nanosleep tick every dt (CLOCK_MONOTONIC); between ticks the
 *     thread waits on the command subscription; the first valid command of an interval is
 *     integrated at once, a later one counts as stale; a tick with no fresh command is late
 *     (missing before any command) and integrates the command held (zero before any). Every
 *     tick period goes to a ring Python drains, so the summary's median / p99 / max are the
 *     python plant's statistics of every period.
 *   a full KEEP_ALL queue (rcl_publish fails): wait 10 ms and retry, counted (publish_waits,
 *     publish_wait_s); nothing is lost.
 * Python keeps the start check (the matched counts are read here: ibnlf_plant_count), the
 * diagnostics, the log lines (events drained from a ring: bad commands, timeouts, publish
 * waits) and the summary (the counters below).
 */

#include "engine.c"

#include <errno.h>
#include <limits.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <time.h>

#include <rcl/rcl.h>
#include <rcl/error_handling.h>
#include <rosidl_runtime_c/string_functions.h>
#include <rosidl_runtime_c/primitives_sequence_functions.h>
#include <geometry_msgs/msg/point_stamped.h>
#include <rosgraph_msgs/msg/clock.h>
#include <sensor_msgs/msg/joint_state.h>
#include <std_msgs/msg/float64_multi_array.h>

/* The run's constants (PlantConfig). Mirrored by sim_plant/compiled.py. */
typedef struct {
    PlantParams pl;             /* engine.c's arm: RRPDynamics, dt, the effort clip, substeps */
    double m3;                  /* RRPDynamics.m3 before the payload step */
    double m3_step;             /* and after it */
    double disturbance[3];
    double disturbance_start;   /* [s] */
    double payload_step_time;   /* [s]; negative: none */
    double q0[3], dq0[3];
    double command_timeout;     /* [s] lockstep */
    double state_delay;         /* [s] lockstep injection */
    i64 end_step;               /* round(duration / dt); < 0: run forever */
    i64 realtime;
    i64 drop_state_every, drop_command_every;
} PlantSpec;

/* SimulatedArm's state */
typedef struct {
    double q[3], dq[3], applied[3];
    double m3;
    i64 k;                      /* the state is at t = k dt */
    i64 stepped;                /* the payload step happened */
} PlantArm;

/* counters: the summary's, in its order, then the node's own */
enum { C_STEPS, C_BAD, C_STALE, C_FAULT, C_FOREIGN, C_MISSING, C_LATE, C_TIMEOUTS, C_RESENT,
       C_DROPPED_STATES, C_DROPPED_COMMANDS, C_PUBLISH_WAITS, C_PUBLISH_WAIT_NS, C_K,
       C_STATUS, C_EVENTS_DROPPED, C_PERIODS_DROPPED, C_ERRORS, C_TAKEN, C_PUBLISHED,
       C_N };
/* status */
enum { S_IDLE = 0, S_RUNNING = 1, S_DONE = 2, S_DIVERGED = 3, S_FAILED = 4, S_STOPPED = 5 };
/* events for Python's log */
enum { E_BAD = 1, E_TIMEOUT = 2, E_PUBLISH_WAIT = 3 };

typedef struct {                /* Mirrored by sim_plant/compiled.py */
    i64 kind, k, n, topic;
    double v[16];
} PlantEvent;

#define EVENTS 1024
#define PERIODS 65536            /* 65 s at 1 kHz; Python drains every 10 ms */
#define SLACK_NS 300000          /* realtime: rcl_wait until this before the tick, then sleep */

typedef struct {
    rcl_node_t *node;
    rcl_context_t *context;
    rcl_subscription_t sub;
    rcl_publisher_t pub[3];      /* /joint_states, /clock, ~/end_effector */
    rcl_guard_condition_t guard;
    rcl_wait_set_t ws;
    int entities;
    pthread_t thread;
    int thread_started;
    PlantSpec spec;
    PlantArm arm;
    _Atomic int stop, begun;
    _Atomic i64 c[C_N];
    double diverged_q[3], diverged_dq[3];
    /* rings, C -> Python */
    PlantEvent events[EVENTS];
    _Atomic i64 ev_head, ev_tail;
    i64 periods[PERIODS];
    _Atomic i64 per_head, per_tail;
    char error[1100];
    /* the loop's own state */
    int waiting;
    i64 waiting_since;
    double held[3];             /* lockstep: the command in effect */
    double latest[3];           /* realtime: the latest valid command */
    int have_latest, fresh;
    i64 commands_seen;
    i64 last_tick;
    char frame_id[256];
    char names[3][128];
    sensor_msgs__msg__JointState js;
    rosgraph_msgs__msg__Clock clk;
    geometry_msgs__msg__PointStamped ee;
    std_msgs__msg__Float64MultiArray cmd;
} Plant;

static i64 now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (i64)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void sleep_ns(i64 ns)
{
    struct timespec ts = {ns / 1000000000LL, ns % 1000000000LL};
    while (nanosleep(&ts, &ts) != 0 && errno == EINTR) {}
}

/* sleep `seconds`, in slices of at most 50 ms, until then or a stop request */
static void sleep_unless_stopped(_Atomic int *stop, double seconds)
{
    double end = (double)now_ns() * 1e-9 + seconds;
    while (!atomic_load(stop)) {
        double left = end - (double)now_ns() * 1e-9;
        if (left <= 0.0)
            break;
        sleep_ns(left < 0.05 ? (i64)(left * 1e9) + 1 : 50000000LL);
    }
}

static void set_error(Plant *p, const char *what)
{
    snprintf(p->error, sizeof p->error, "%s: %s", what, rcl_get_error_string().str);
    rcl_reset_error();
}

/* ---- the arm: SimulatedArm without noise ---- */
static void arm_init(PlantArm *a, const PlantSpec *s)
{
    memset(a, 0, sizeof *a);
    for (int i = 0; i < 3; i++) {
        a->q[i] = s->q0[i];
        a->dq[i] = s->dq0[i];
    }
    a->m3 = s->m3;
}

/* SimulatedArm.stamp_ns: int(round(k * dt * 1e9)), ties to even as Python's round */
static i64 arm_stamp(const PlantArm *a, const PlantSpec *s)
{
    return (i64)llrint((double)a->k * s->pl.dt * 1e9);
}

/* SimulatedArm.advance for one arm: 0, or 1 when the new state diverged (integrator.
 * check_state: non-finite, |q| > 1e3 or |dq| > 1e4; the state and k are the diverged ones) */
static int arm_advance(PlantArm *a, const PlantSpec *s, const double *cmd)
{
    double t = (double)a->k * s->pl.dt;
    double tau[3];
    for (int i = 0; i < 3; i++) {
        /* np.clip(cmd, -limit, limit) = min(max(cmd, -limit), limit) */
        tau[i] = pmin(pmax(cmd[i], -s->pl.effort_limit[i]), s->pl.effort_limit[i]);
        if (t >= s->disturbance_start)
            tau[i] = tau[i] + s->disturbance[i];
        a->applied[i] = tau[i];
    }
    if (0.0 <= s->payload_step_time && s->payload_step_time <= t && !a->stepped) {
        a->stepped = 1;
        a->m3 = s->m3_step;
    }
    rk4(a->q, a->dq, tau, s->pl.dt, a->m3, &s->pl);
    a->k += 1;
    for (int i = 0; i < 3; i++)
        if (!(fabs(a->q[i]) <= 1e3 && fabs(a->dq[i]) <= 1e4))
            return 1;
    return 0;
}

/* ---- Python's int() of a label's tail, for ASCII text ----
 * Surrounding ASCII whitespace (space, \t \n \v \f \r: Py_ISSPACE), an optional sign,
 * decimal digits with single underscores between them, at most 4300 digits (Python's
 * default int_max_str_digits). 1: an int (*overflow when it does not fit int64: no state has
 * that stamp), 0: int() raises ValueError. Non-ASCII text (which int() may accept: other
 * scripts' digits and spaces) is 0 here: docs/performance.md. */
static int py_space(unsigned char ch)
{
    return ch == ' ' || (ch >= '\t' && ch <= '\r');
}

static int py_int(const char *str, i64 *out, int *overflow)
{
    const unsigned char *s = (const unsigned char *)str;
    for (const unsigned char *c = s; *c; c++)
        if (*c >= 0x80)
            return 0;
    while (py_space(*s))
        s++;
    int neg = 0;
    if (*s == '+' || *s == '-') {
        neg = *s == '-';
        s++;
    }
    if (!(*s >= '0' && *s <= '9'))
        return 0;
    unsigned long long v = 0;
    int big = 0, digits = 0;
    for (;;) {
        if (*s >= '0' && *s <= '9') {
            unsigned d = (unsigned)(*s - '0');
            if (v > (ULLONG_MAX - d) / 10ULL)
                big = 1;
            else
                v = v * 10ULL + d;
            digits++;
            s++;
        } else if (*s == '_' && s[1] >= '0' && s[1] <= '9') {
            s++;
        } else {
            break;
        }
    }
    while (py_space(*s))
        s++;
    if (*s != '\0' || digits > 4300)
        return 0;
    *overflow = 0;
    if (big || (!neg && v > (unsigned long long)INT64_MAX) ||
        (neg && v > (unsigned long long)INT64_MAX + 1ULL)) {
        *overflow = 1;
        *out = 0;
    } else if (neg) {
        *out = v == (unsigned long long)INT64_MAX + 1ULL ? INT64_MIN : -(i64)v;
    } else {
        *out = (i64)v;
    }
    return 1;
}

/* conversions.command_is_fault / command_stamp: 1 fault, 2 stamped (*stamp, *overflow),
 * 0 neither (foreign) */
static int classify(const std_msgs__msg__Float64MultiArray *m, i64 *stamp, int *overflow)
{
    if (m->layout.dim.size == 0)
        return 0;
    const char *label = m->layout.dim.data[0].label.data;
    if (label == NULL)
        return 0;
    if (strncmp(label, "fault", 5) == 0)
        return 1;
    if (strncmp(label, "stamp=", 6) != 0)
        return 0;
    return py_int(label + 6, stamp, overflow) ? 2 : 0;
}

/* ---- output ---- */
static void event(Plant *p, i64 kind, i64 topic, const double *v, i64 n)
{
    i64 h = atomic_load_explicit(&p->ev_head, memory_order_relaxed);
    i64 t = atomic_load_explicit(&p->ev_tail, memory_order_acquire);
    if (h - t >= EVENTS) {
        atomic_fetch_add(&p->c[C_EVENTS_DROPPED], 1);
        return;
    }
    PlantEvent *e = &p->events[h % EVENTS];
    memset(e, 0, sizeof *e);
    e->kind = kind;
    e->k = p->arm.k;
    e->n = n;
    e->topic = topic;
    for (i64 i = 0; i < n && i < 16; i++)
        e->v[i] = v[i];
    atomic_store_explicit(&p->ev_head, h + 1, memory_order_release);
}

static void period(Plant *p, i64 ns)
{
    i64 h = atomic_load_explicit(&p->per_head, memory_order_relaxed);
    i64 t = atomic_load_explicit(&p->per_tail, memory_order_acquire);
    if (h - t >= PERIODS) {
        atomic_fetch_add(&p->c[C_PERIODS_DROPPED], 1);
        return;
    }
    p->periods[h % PERIODS] = ns;
    atomic_store_explicit(&p->per_head, h + 1, memory_order_release);
}

/* publish; when the KEEP_ALL queue is full (rcl_publish fails), wait 10 ms and retry until
 * it goes out or the node stops. 0 published, -1 stopped. */
static int publish(Plant *p, int which, const void *msg)
{
    i64 t0 = 0;
    for (;;) {
        if (rcl_publish(&p->pub[which], msg, NULL) == RCL_RET_OK)
            break;
        rcl_reset_error();
        if (atomic_load(&p->stop))
            return -1;
        if (t0 == 0) {
            t0 = now_ns();
            event(p, E_PUBLISH_WAIT, which, NULL, 0);
        }
        sleep_ns(10000000LL);
    }
    atomic_fetch_add(&p->c[C_PUBLISHED], 1);
    if (t0 != 0) {
        atomic_fetch_add(&p->c[C_PUBLISH_WAITS], 1);
        atomic_fetch_add(&p->c[C_PUBLISH_WAIT_NS], now_ns() - t0);
    }
    return 0;
}

static int at_end(const Plant *p)
{
    return p->spec.end_step >= 0 && p->arm.k >= p->spec.end_step;
}

static void finish(Plant *p, int status)
{
    p->waiting = 0;
    atomic_store(&p->c[C_STATUS], status);
}

/* PlantNode._advance: 0, or -1 diverged (the run finished) */
static int advance(Plant *p, const double *tau)
{
    int bad = arm_advance(&p->arm, &p->spec, tau);
    atomic_store(&p->c[C_K], p->arm.k);
    if (bad) {
        memcpy(p->diverged_q, p->arm.q, sizeof p->diverged_q);
        memcpy(p->diverged_dq, p->arm.dq, sizeof p->diverged_dq);
        finish(p, S_DIVERGED);
        return -1;
    }
    atomic_fetch_add(&p->c[C_STEPS], 1);
    return 0;
}

/* PlantNode._publish_state */
static void publish_state(Plant *p)
{
    const PlantSpec *s = &p->spec;
    i64 n = s->drop_state_every;
    if (!s->realtime) {
        while (n && p->arm.k > 0 && p->arm.k % n == 0 && !at_end(p)) {
            atomic_fetch_add(&p->c[C_DROPPED_STATES], 1);
            if (advance(p, p->held) != 0)
                return;
        }
        if (s->state_delay > 0.0)
            sleep_unless_stopped(&p->stop, s->state_delay);
    } else if (n && p->arm.k > 0 && p->arm.k % n == 0) {
        atomic_fetch_add(&p->c[C_DROPPED_STATES], 1);
        return;
    }
    i64 stamp = arm_stamp(&p->arm, s);
    int32_t sec = (int32_t)(stamp / 1000000000LL);
    uint32_t nsec = (uint32_t)(stamp % 1000000000LL);
    p->js.header.stamp.sec = sec;
    p->js.header.stamp.nanosec = nsec;
    for (int i = 0; i < 3; i++) {
        p->js.position.data[i] = p->arm.q[i];
        p->js.velocity.data[i] = p->arm.dq[i];
        p->js.effort.data[i] = p->arm.applied[i];
    }
    p->waiting_since = now_ns();
    p->waiting = 1;
    if (publish(p, 0, &p->js) != 0)      /* first: the controller starts while we go on */
        return;
    p->clk.clock.sec = sec;
    p->clk.clock.nanosec = nsec;
    if (publish(p, 1, &p->clk) != 0)
        return;
    double x[3], J[3][3];
    fk_jac(p->arm.q, s->pl.l1, x, J);
    p->ee.header.stamp.sec = sec;
    p->ee.header.stamp.nanosec = nsec;
    p->ee.point.x = x[0];
    p->ee.point.y = x[1];
    p->ee.point.z = x[2];
    publish(p, 2, &p->ee);
}

/* PlantNode._on_command */
static void on_command(Plant *p, const std_msgs__msg__Float64MultiArray *m)
{
    size_t n = m->data.size;
    int ok = n == 3;
    for (size_t i = 0; ok && i < n; i++)
        if (!isfinite(m->data.data[i]))
            ok = 0;
    if (!ok) {
        atomic_fetch_add(&p->c[C_BAD], 1);
        event(p, E_BAD, 0, m->data.data, (i64)n);
        return;
    }
    double tau[3] = {m->data.data[0], m->data.data[1], m->data.data[2]};
    i64 st = atomic_load(&p->c[C_STATUS]);
    if (st != S_IDLE && st != S_RUNNING)
        return;
    if (!atomic_load(&p->begun)) {            /* nothing asked for it yet */
        atomic_fetch_add(&p->c[C_STALE], 1);
        return;
    }
    if (p->spec.realtime) {
        if (p->fresh) {
            atomic_fetch_add(&p->c[C_STALE], 1);
            return;
        }
        memcpy(p->latest, tau, sizeof tau);
        p->have_latest = p->fresh = 1;
        if (!at_end(p))
            advance(p, tau);
        return;
    }
    i64 stamp = 0;
    int overflow = 0;
    int kind = classify(m, &stamp, &overflow);
    if (kind == 1) {
        atomic_fetch_add(&p->c[C_FAULT], 1);
        return;
    }
    if (kind == 0) {
        atomic_fetch_add(&p->c[C_FOREIGN], 1);
        return;
    }
    if (!p->waiting || overflow || stamp != arm_stamp(&p->arm, &p->spec)) {
        atomic_fetch_add(&p->c[C_STALE], 1);
        return;
    }
    p->commands_seen++;
    i64 every = p->spec.drop_command_every;
    if (every && p->commands_seen % every == 0) {
        atomic_fetch_add(&p->c[C_DROPPED_COMMANDS], 1);
        memcpy(tau, p->held, sizeof tau);
    }
    memcpy(p->held, tau, sizeof tau);
    p->waiting = 0;
    if (at_end(p)) {
        finish(p, S_DONE);
        return;
    }
    if (advance(p, tau) == 0)
        publish_state(p);
}

/* PlantNode._tick */
static void tick(Plant *p, i64 t_now)
{
    if (p->last_tick != 0)
        period(p, t_now - p->last_tick);
    p->last_tick = t_now;
    if (at_end(p)) {
        finish(p, S_DONE);
        return;
    }
    if (!p->fresh) {
        /* no answer in time: the arm moves on with the command held, as a real one would */
        atomic_fetch_add(&p->c[p->have_latest ? C_LATE : C_MISSING], 1);
        double zero[3] = {0.0, 0.0, 0.0};
        if (advance(p, p->have_latest ? p->latest : zero) != 0)
            return;
    }
    p->fresh = 0;
    publish_state(p);
}

static int running(Plant *p)
{
    i64 st = atomic_load(&p->c[C_STATUS]);
    return !atomic_load(&p->stop) && (st == S_IDLE || st == S_RUNNING);
}

/* take every queued command; -1 on an rcl error */
static int take_all(Plant *p)
{
    while (running(p)) {
        rmw_message_info_t info;
        rcl_ret_t r = rcl_take(&p->sub, &p->cmd, &info, NULL);
        if (r == RCL_RET_SUBSCRIPTION_TAKE_FAILED)
            return 0;
        if (r != RCL_RET_OK) {
            set_error(p, "rcl_take /effort_controller/commands");
            return -1;
        }
        atomic_fetch_add(&p->c[C_TAKEN], 1);
        on_command(p, &p->cmd);
    }
    return 0;
}

/* wait up to timeout_ns for a command (or the guard), then take what came; -1 on an error */
static int wait_take(Plant *p, i64 timeout_ns)
{
    if (timeout_ns < 0)
        timeout_ns = 0;
    if (rcl_wait_set_clear(&p->ws) != RCL_RET_OK ||
        rcl_wait_set_add_subscription(&p->ws, &p->sub, NULL) != RCL_RET_OK ||
        rcl_wait_set_add_guard_condition(&p->ws, &p->guard, NULL) != RCL_RET_OK) {
        set_error(p, "rcl_wait_set_add");
        return -1;
    }
    rcl_ret_t r = rcl_wait(&p->ws, timeout_ns);
    if (r == RCL_RET_TIMEOUT)
        return 0;
    if (r != RCL_RET_OK) {
        set_error(p, "rcl_wait");
        return -1;
    }
    if (p->ws.subscriptions[0] != NULL)
        return take_all(p);
    return 0;
}

static void *run(void *arg)
{
    Plant *p = arg;
    int err = 0;
    /* before the start: commands are counted (bad, or stale: nothing asked for them) */
    while (!err && running(p) && !atomic_load(&p->begun))
        err = wait_take(p, 50000000LL);
    if (!err && running(p)) {
        atomic_store(&p->c[C_STATUS], S_RUNNING);
        publish_state(p);
    }
    const i64 dt_ns = llrint(p->spec.pl.dt * 1e9);
    i64 next = now_ns() + dt_ns;
    while (!err && running(p)) {
        if (!p->spec.realtime) {
            i64 to = 100000000LL;
            if (p->waiting) {            /* in double: a timeout of years must not overflow */
                double left = p->spec.command_timeout
                              - (double)(now_ns() - p->waiting_since) * 1e-9;
                if (left < 0.1)
                    to = left > 0.0 ? (i64)(left * 1e9) + 1 : 0;
            }
            err = wait_take(p, to);
            if (err || !running(p))
                break;
            if (p->waiting &&
                (double)(now_ns() - p->waiting_since) * 1e-9 > p->spec.command_timeout) {
                atomic_fetch_add(&p->c[C_TIMEOUTS], 1);
                event(p, E_TIMEOUT, 0, NULL, 0);
                atomic_fetch_add(&p->c[C_RESENT], 1);
                publish_state(p);
            }
            continue;
        }
        i64 t = now_ns();
        if (t < next - SLACK_NS) {
            err = wait_take(p, next - SLACK_NS - t);
            continue;
        }
        struct timespec ts = {next / 1000000000LL, next % 1000000000LL};
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {}
        err = take_all(p);                  /* what came before the tick answers this interval */
        if (err || !running(p))
            break;
        t = now_ns();
        tick(p, t);
        next += dt_ns;
        if (next < t)                       /* fell behind: do not try to catch up */
            next = t + dt_ns;
    }
    if (err) {
        atomic_fetch_add(&p->c[C_ERRORS], 1);
        atomic_store(&p->c[C_STATUS], S_FAILED);
    } else if (atomic_load(&p->stop)) {
        i64 st = atomic_load(&p->c[C_STATUS]);
        if (st == S_IDLE || st == S_RUNNING)
            atomic_store(&p->c[C_STATUS], S_STOPPED);
    }
    return NULL;
}

/* ---- the Python interface (sim_plant/compiled.py) ---- */
size_t ibnlf_plant_sizes(i64 which)
{
    switch (which) {
    case 0: return sizeof(PlantSpec);
    case 1: return sizeof(PlantEvent);
    case 2: return offsetof(PlantSpec, m3);
    case 3: return offsetof(PlantSpec, drop_command_every);
    case 4: return C_N;
    default: return 0;
    }
}

const char *ibnlf_plant_error(Plant *p) { return p->error; }

static void destroy_entities(Plant *p)
{
    if (p->entities & 32)
        if (rcl_wait_set_fini(&p->ws) != RCL_RET_OK) {}
    if (p->entities & 16)
        if (rcl_guard_condition_fini(&p->guard) != RCL_RET_OK) {}
    for (int i = 0; i < 3; i++)
        if (p->entities & (2 << i))
            if (rcl_publisher_fini(&p->pub[i], p->node) != RCL_RET_OK) {}
    if (p->entities & 1)
        if (rcl_subscription_fini(&p->sub, p->node) != RCL_RET_OK) {}
    rcl_reset_error();
    p->entities = 0;
}

static void fini_messages(Plant *p)
{
    sensor_msgs__msg__JointState__fini(&p->js);
    rosgraph_msgs__msg__Clock__fini(&p->clk);
    geometry_msgs__msg__PointStamped__fini(&p->ee);
    std_msgs__msg__Float64MultiArray__fini(&p->cmd);
}

static int init_messages(Plant *p)
{
    if (!sensor_msgs__msg__JointState__init(&p->js) ||
        !rosgraph_msgs__msg__Clock__init(&p->clk) ||
        !geometry_msgs__msg__PointStamped__init(&p->ee) ||
        !std_msgs__msg__Float64MultiArray__init(&p->cmd))
        return -1;
    if (!rosidl_runtime_c__String__Sequence__init(&p->js.name, 3) ||
        !rosidl_runtime_c__double__Sequence__init(&p->js.position, 3) ||
        !rosidl_runtime_c__double__Sequence__init(&p->js.velocity, 3) ||
        !rosidl_runtime_c__double__Sequence__init(&p->js.effort, 3))
        return -1;
    for (int i = 0; i < 3; i++)
        if (!rosidl_runtime_c__String__assign(&p->js.name.data[i], p->names[i]))
            return -1;
    if (!rosidl_runtime_c__String__assign(&p->ee.header.frame_id, p->frame_id))
        return -1;
    return 0;
}

/* The plant's rcl entities on the node `node` of context `context` (rclpy's handles), for
 * the joints `names` (3, the JointState's order) and ~/end_effector's frame `frame_id`,
 * with the run's constants `spec`. NULL with `error` filled when rcl refuses. The thread
 * starts with ibnlf_plant_start and publishes its first state at ibnlf_plant_begin. */
Plant *ibnlf_plant_create(void *node, void *context, const PlantSpec *spec,
                          const char *const *names, const char *frame_id, char *error,
                          size_t error_size)
{
    Plant *p = calloc(1, sizeof *p);
    if (p == NULL) {
        snprintf(error, error_size, "out of memory");
        return NULL;
    }
    /* every page faulted in now, not on first touch in the 1 kHz thread (as hotpath_rt.c) */
    touch_pages(p, sizeof *p);
    p->node = node;
    p->context = context;
    p->spec = *spec;
    arm_init(&p->arm, &p->spec);
    for (int j = 0; j < 3; j++)
        snprintf(p->names[j], sizeof p->names[j], "%s", names[j]);
    snprintf(p->frame_id, sizeof p->frame_id, "%s", frame_id);
    rcl_allocator_t alloc = rcl_get_default_allocator();
    p->sub = rcl_get_zero_initialized_subscription();
    rcl_subscription_options_t so = rcl_subscription_get_default_options();
    so.qos = rmw_qos_profile_default;          /* rclpy's depth 10: KEEP_LAST 10, reliable */
    if (rcl_subscription_init(&p->sub, p->node,
                              ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, Float64MultiArray),
                              "/effort_controller/commands", &so) != RCL_RET_OK) {
        set_error(p, "rcl_subscription_init /effort_controller/commands");
        goto fail;
    }
    p->entities |= 1;
    rcl_publisher_options_t po = rcl_publisher_get_default_options();
    po.qos = rmw_qos_profile_default;
    if (spec->realtime) {                      /* hotpath.HIGH_RATE_DEPTH */
        po.qos.history = RMW_QOS_POLICY_HISTORY_KEEP_LAST;
        po.qos.depth = 100;
    } else {                                   /* hotpath.LOSSLESS_QOS */
        po.qos.history = RMW_QOS_POLICY_HISTORY_KEEP_ALL;
    }
    const rosidl_message_type_support_t *ts[3] = {
        ROSIDL_GET_MSG_TYPE_SUPPORT(sensor_msgs, msg, JointState),
        ROSIDL_GET_MSG_TYPE_SUPPORT(rosgraph_msgs, msg, Clock),
        ROSIDL_GET_MSG_TYPE_SUPPORT(geometry_msgs, msg, PointStamped)};
    const char *topics[3] = {"/joint_states", "/clock", "~/end_effector"};
    for (int i = 0; i < 3; i++) {
        p->pub[i] = rcl_get_zero_initialized_publisher();
        if (rcl_publisher_init(&p->pub[i], p->node, ts[i], topics[i], &po) != RCL_RET_OK) {
            char what[64];
            snprintf(what, sizeof what, "rcl_publisher_init %s", topics[i]);
            set_error(p, what);
            goto fail;
        }
        p->entities |= 2 << i;
    }
    p->guard = rcl_get_zero_initialized_guard_condition();
    if (rcl_guard_condition_init(&p->guard, p->context,
                                 rcl_guard_condition_get_default_options()) != RCL_RET_OK) {
        set_error(p, "rcl_guard_condition_init");
        goto fail;
    }
    p->entities |= 16;
    p->ws = rcl_get_zero_initialized_wait_set();
    if (rcl_wait_set_init(&p->ws, 1, 1, 0, 0, 0, 0, p->context, alloc) != RCL_RET_OK) {
        set_error(p, "rcl_wait_set_init");
        goto fail;
    }
    p->entities |= 32;
    if (init_messages(p) != 0) {
        snprintf(p->error, sizeof p->error, "cannot allocate the messages");
        goto fail;
    }
    return p;
fail:
    snprintf(error, error_size, "%s", p->error);
    destroy_entities(p);
    fini_messages(p);
    free(p);
    return NULL;
}

int ibnlf_plant_start(Plant *p)
{
    if (pthread_create(&p->thread, NULL, run, p) != 0)
        return -1;
    p->thread_started = 1;
    return 0;
}

static void wake(Plant *p)
{
    if (p->entities & 16)
        if (rcl_trigger_guard_condition(&p->guard) != RCL_RET_OK) {}
    rcl_reset_error();
}

/* the start check passed: publish the first state (and, realtime, tick from now on) */
void ibnlf_plant_begin(Plant *p)
{
    atomic_store(&p->begun, 1);
    wake(p);
}

/* the counters (C_*) */
i64 ibnlf_plant_counter(Plant *p, i64 which)
{
    if (which < 0 || which >= C_N)
        return -1;
    return atomic_load(&p->c[which]);
}

/* matched readers of publisher 0 /joint_states, 1 /clock, 2 ~/end_effector; 3: matched
 * writers of the commands; -1 on an error */
i64 ibnlf_plant_count(Plant *p, i64 which)
{
    size_t n = 0;
    rcl_ret_t r;
    if (which >= 0 && which < 3)
        r = rcl_publisher_get_subscription_count(&p->pub[which], &n);
    else if (which == 3)
        r = rcl_subscription_get_publisher_count(&p->sub, &n);
    else
        return -1;
    if (r != RCL_RET_OK) {
        rcl_reset_error();
        return -1;
    }
    return (i64)n;
}

/* C -> Python: up to max events */
i64 ibnlf_plant_events(Plant *p, PlantEvent *out, i64 max)
{
    i64 t = atomic_load_explicit(&p->ev_tail, memory_order_relaxed);
    i64 h = atomic_load_explicit(&p->ev_head, memory_order_acquire);
    i64 n = 0;
    for (; t < h && n < max; t++, n++)
        out[n] = p->events[t % EVENTS];
    atomic_store_explicit(&p->ev_tail, t, memory_order_release);
    return n;
}

/* C -> Python: up to max tick periods [ns] */
i64 ibnlf_plant_periods(Plant *p, i64 *out, i64 max)
{
    i64 t = atomic_load_explicit(&p->per_tail, memory_order_relaxed);
    i64 h = atomic_load_explicit(&p->per_head, memory_order_acquire);
    i64 n = 0;
    for (; t < h && n < max; t++, n++)
        out[n] = p->periods[t % PERIODS];
    atomic_store_explicit(&p->per_tail, t, memory_order_release);
    return n;
}

/* the diverged state (valid once the status is S_DIVERGED): out = q, dq */
void ibnlf_plant_diverged(Plant *p, double *out)
{
    memcpy(out, p->diverged_q, sizeof p->diverged_q);
    memcpy(out + 3, p->diverged_dq, sizeof p->diverged_dq);
}

/* Wait up to timeout_s for every reliable reader of publisher `which` to acknowledge every
 * sample: 1 all acked. */
int ibnlf_plant_wait_acked(Plant *p, i64 which, double timeout_s)
{
    if (which < 0 || which > 2 || !(p->entities & (2 << which)))
        return 1;
    rcl_ret_t r = rcl_publisher_wait_for_all_acked(&p->pub[which], (int64_t)(timeout_s * 1e9));
    rcl_reset_error();
    return r == RCL_RET_OK;
}

/* Ask the thread to stop (a publish waiting for room gives up), join it. Safe twice. */
void ibnlf_plant_stop(Plant *p)
{
    atomic_store(&p->stop, 1);
    wake(p);
    if (p->thread_started) {
        pthread_join(p->thread, NULL);
        p->thread_started = 0;
    }
}

/* Stop, then destroy the rcl entities (before the node is destroyed) and free. */
void ibnlf_plant_destroy(Plant *p)
{
    if (p == NULL)
        return;
    ibnlf_plant_stop(p);
    destroy_entities(p);
    fini_messages(p);
    free(p);
}

/* The arm without rcl, for test/unit/sim_plant/test_plant_rt.py: n samples of
 * SimulatedArm.advance with the commands cmds (n, 3) from the spec's initial state; q, dq
 * (n + 1, 3) the states from t = 0, applied (n, 3) the applied efforts, stamps (n + 1,) the
 * header stamps [ns]. Returns the samples done: n, or the sample k + 1 at which the state
 * diverged (its state is the last row written). */
i64 ibnlf_plant_steps(const PlantSpec *spec, i64 n, const double *cmds, double *q, double *dq,
                      double *applied, i64 *stamps)
{
    PlantArm a;
    arm_init(&a, spec);
    memcpy(q, a.q, sizeof a.q);
    memcpy(dq, a.dq, sizeof a.dq);
    stamps[0] = arm_stamp(&a, spec);
    for (i64 k = 0; k < n; k++) {
        int bad = arm_advance(&a, spec, cmds + 3 * k);
        memcpy(q + 3 * (k + 1), a.q, sizeof a.q);
        memcpy(dq + 3 * (k + 1), a.dq, sizeof a.dq);
        memcpy(applied + 3 * k, a.applied, sizeof a.applied);
        stamps[k + 1] = arm_stamp(&a, spec);
        if (bad)
            return k + 1;
    }
    return n;
}

/* conversions.command_stamp of a label, for the same test: 1 fault, 2 a stamp (out[0], and
 * out[1] = 1 when it does not fit int64), 0 foreign */
int ibnlf_plant_classify(const char *label, i64 *out)
{
    std_msgs__msg__MultiArrayDimension dim;
    memset(&dim, 0, sizeof dim);
    dim.label.data = (char *)label;
    dim.label.size = strlen(label);
    dim.label.capacity = dim.label.size + 1;
    std_msgs__msg__Float64MultiArray m;
    memset(&m, 0, sizeof m);
    m.layout.dim.data = &dim;
    m.layout.dim.size = 1;
    m.layout.dim.capacity = 1;
    i64 stamp = 0;
    int overflow = 0;
    int r = classify(&m, &stamp, &overflow);
    out[0] = stamp;
    out[1] = overflow;
    return r;
}
