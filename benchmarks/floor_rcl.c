/* The floor of the realtime benchmark in C on rcl, with no interpreter anywhere: the
 * plant-and-echo topology of floor_plant.py + echo_node.py, each end a C program.
 *
 *   floor_rcl plant SECONDS   plant_rt.c's realtime loop: an rcl wait set until 0.3 ms before
 *                             each 1 kHz deadline, clock_nanosleep to it, the answers taken,
 *                             the tick counted late when none answered the previous tick's
 *                             state (missing before the first answer), a past deadline not
 *                             caught up; a JointState on /bench/ping each tick; at the end one
 *                             line, "floor summary: {json}"
 *   floor_rcl echo            one Float64MultiArray on /bench/pong per JointState, from an
 *                             rcl wait set (what the compiled controller's thread does,
 *                             without the law), until SIGINT/SIGTERM
 *   floor_rcl listen FILE     the realtime benchmark's listener on the commands: the DDS
 *                             source timestamp [ns] of every Float64MultiArray on
 *                             /bench/pong whose first dimension's label starts with
 *                             "stamp=" (a command that answered a state), one a line into
 *                             FILE at SIGINT/SIGTERM; in C so that the instrument does not
 *                             load the 2 cores it measures (an rclpy subscriber taking 1,000
 *                             messages a second used 40 % of a core)
 *
 * FLOOR_RCL_PING / FLOOR_RCL_PONG name other topics (/joint_states, /effort_controller/
 * commands: one end then faces a node of the package, and each half of the package's loop
 * can be measured against the floor's other half), FLOOR_RCL_Q the three positions the plant
 * sends (zeros by default), FLOOR_RCL_LATE_LOG a file for the plant's late ticks (tick,
 * seconds since the start), to see when they happen.
 *
 * bench.py's floors build it with cc against the same rcl as the compiled hot paths
 * (rt_build.ros_prefix) and run both at normal priority, or both on SCHED_FIFO with
 * "chrt -f N": the same wiring as realtime_compiled_plant_compiled minus the package's
 * Python, its law and its drains. The discovery range defaults to LOCALHOST here when unset
 * (a benchmark never needs the network). */
#include <rcl/error_handling.h>
#include <rcl/rcl.h>
#include <rosidl_runtime_c/primitives_sequence_functions.h>
#include <rosidl_runtime_c/string_functions.h>
#include <sensor_msgs/msg/joint_state.h>
#include <std_msgs/msg/float64_multi_array.h>

#include <errno.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define SLACK_NS 300000LL            /* plant_rt.c's: rcl_wait until this before the tick */

static volatile sig_atomic_t stop_asked;

static void on_signal(int s)
{
    (void)s;
    stop_asked = 1;
}

#define CHECK(call)                                                                     \
    do {                                                                                \
        if ((call) != RCL_RET_OK) {                                                     \
            fprintf(stderr, "floor_rcl: %s failed: %s\n", #call,                        \
                    rcl_get_error_string().str);                                        \
            return 1;                                                                   \
        }                                                                               \
    } while (0)

static long long now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

static int cmp_ll(const void *a, const void *b)
{
    long long x = *(const long long *)a, y = *(const long long *)b;
    return (x > y) - (x < y);
}

static double pct_ms(long long *v, size_t n, double q)
{
    if (n == 0)
        return 0.0;
    qsort(v, n, sizeof *v, cmp_ll);
    size_t i = (size_t)(q * (double)(n - 1) + 0.5);
    return (double)v[i] / 1e6;
}

/* rcl_take every waiting message of sub into msg; how many */
static int take_all(rcl_subscription_t *sub, void *msg)
{
    int n = 0;
    rmw_message_info_t info;
    while (rcl_take(sub, msg, &info, NULL) == RCL_RET_OK)
        n++;
    return n;
}

/* every mode's start: DDS on loopback unless told otherwise, SIGINT/SIGTERM ask to stop,
 * rcl initialised and one node named `name` */
static int open_node(const char *name, rcl_context_t *ctx, rcl_node_t *node)
{
    if (getenv("ROS_AUTOMATIC_DISCOVERY_RANGE") == NULL)
        setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST", 1);
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    rcl_init_options_t io = rcl_get_zero_initialized_init_options();
    CHECK(rcl_init_options_init(&io, rcl_get_default_allocator()));
    *ctx = rcl_get_zero_initialized_context();
    CHECK(rcl_init(0, NULL, &io, ctx));
    *node = rcl_get_zero_initialized_node();
    rcl_node_options_t no = rcl_node_get_default_options();
    CHECK(rcl_node_init(node, name, "", ctx, &no));
    return 0;
}

static void close_node(rcl_context_t *ctx, rcl_node_t *node)
{
    (void)rcl_node_fini(node);
    (void)rcl_shutdown(ctx);
    (void)rcl_context_fini(ctx);
}

/* floor_rcl listen FILE (the header) */
static int listen_main(const char *path)
{
    const char *pong = getenv("FLOOR_RCL_PONG") ? getenv("FLOOR_RCL_PONG") : "/bench/pong";
    rcl_allocator_t alloc = rcl_get_default_allocator();
    rcl_context_t ctx;
    rcl_node_t node;
    if (open_node("bench_listener", &ctx, &node) != 0)
        return 1;
    rcl_subscription_t sub = rcl_get_zero_initialized_subscription();
    rcl_subscription_options_t so = rcl_subscription_get_default_options();
    so.qos.depth = 1000;                      /* the rclpy listener's depth */
    CHECK(rcl_subscription_init(&sub, &node,
                                ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, Float64MultiArray),
                                pong, &so));
    rcl_wait_set_t ws = rcl_get_zero_initialized_wait_set();
    CHECK(rcl_wait_set_init(&ws, 1, 0, 0, 0, 0, 0, &ctx, alloc));
    std_msgs__msg__Float64MultiArray m;
    std_msgs__msg__Float64MultiArray__init(&m);
    size_t cap = 1 << 16, n = 0;
    long long *ts = malloc(cap * sizeof *ts);
    if (ts == NULL)
        return 1;
    printf("floor_rcl listen: ready\n");
    fflush(stdout);
    int failed = 0;                           /* an error ends the wait; what came is kept */
    while (!stop_asked && !failed) {
        if (rcl_wait_set_clear(&ws) != RCL_RET_OK ||
            rcl_wait_set_add_subscription(&ws, &sub, NULL) != RCL_RET_OK) {
            fprintf(stderr, "floor_rcl listen: wait set: %s\n", rcl_get_error_string().str);
            failed = 1;
            break;
        }
        rcl_ret_t r = rcl_wait(&ws, 100000000LL);
        if (r == RCL_RET_TIMEOUT) {
            rcl_reset_error();
            continue;
        }
        if (r != RCL_RET_OK) {
            fprintf(stderr, "floor_rcl listen: rcl_wait: %s\n", rcl_get_error_string().str);
            failed = 1;
            break;
        }
        rmw_message_info_t info;
        while (rcl_take(&sub, &m, &info, NULL) == RCL_RET_OK) {
            if (m.layout.dim.size == 0 || m.layout.dim.data[0].label.data == NULL ||
                strncmp(m.layout.dim.data[0].label.data, "stamp=", 6) != 0)
                continue;
            if (n == cap) {
                long long *more = realloc(ts, 2 * cap * sizeof *ts);
                if (more == NULL) {
                    fprintf(stderr, "floor_rcl listen: out of memory at %zu stamps\n", n);
                    failed = 1;
                    break;
                }
                ts = more;
                cap *= 2;
            }
            ts[n++] = (long long)info.source_timestamp;
        }
    }
    FILE *f = fopen(path, "w");
    if (f == NULL) {
        fprintf(stderr, "floor_rcl listen: cannot write %s: %s\n", path, strerror(errno));
        return 1;
    }
    for (size_t k = 0; k < n; k++)
        fprintf(f, "%lld\n", ts[k]);
    fclose(f);
    free(ts);
    std_msgs__msg__Float64MultiArray__fini(&m);
    (void)rcl_wait_set_fini(&ws);
    (void)rcl_subscription_fini(&sub, &node);
    close_node(&ctx, &node);
    return failed;
}

int main(int argc, char **argv)
{
    if (argc < 2 || (strcmp(argv[1], "plant") != 0 && strcmp(argv[1], "echo") != 0 &&
                     strcmp(argv[1], "listen") != 0) ||
        (strcmp(argv[1], "plant") == 0 && (argc < 3 || atof(argv[2]) <= 0.0)) ||
        (strcmp(argv[1], "listen") == 0 && argc < 3)) {
        fprintf(stderr, "usage: floor_rcl plant SECONDS | floor_rcl echo | "
                        "floor_rcl listen FILE\n");
        return 2;
    }
    if (strcmp(argv[1], "listen") == 0)
        return listen_main(argv[2]);
    int plant = strcmp(argv[1], "plant") == 0;
    double seconds = plant ? atof(argv[2]) : 0.0;
    rcl_allocator_t alloc = rcl_get_default_allocator();
    rcl_context_t ctx;
    rcl_node_t node;
    if (open_node(plant ? "bench_floor_rcl_plant" : "bench_floor_rcl_echo", &ctx, &node) != 0)
        return 1;

    const rosidl_message_type_support_t *js =
        ROSIDL_GET_MSG_TYPE_SUPPORT(sensor_msgs, msg, JointState);
    const rosidl_message_type_support_t *fa =
        ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, Float64MultiArray);
    rcl_publisher_t pub = rcl_get_zero_initialized_publisher();
    rcl_publisher_options_t po = rcl_publisher_get_default_options();
    rcl_subscription_t sub = rcl_get_zero_initialized_subscription();
    rcl_subscription_options_t so = rcl_subscription_get_default_options();
    /* FLOOR_RCL_PING / FLOOR_RCL_PONG: other topic names, so that one end can face a node of
     * the package (/joint_states, /effort_controller/commands) and the other half of the
     * package's loop is measured alone; FLOOR_RCL_Q: the positions the plant sends */
    const char *ping = getenv("FLOOR_RCL_PING") ? getenv("FLOOR_RCL_PING") : "/bench/ping";
    const char *pong = getenv("FLOOR_RCL_PONG") ? getenv("FLOOR_RCL_PONG") : "/bench/pong";
    CHECK(rcl_publisher_init(&pub, &node, plant ? js : fa, plant ? ping : pong, &po));
    CHECK(rcl_subscription_init(&sub, &node, plant ? fa : js, plant ? pong : ping, &so));

    sensor_msgs__msg__JointState state;
    std_msgs__msg__Float64MultiArray answer;
    sensor_msgs__msg__JointState__init(&state);
    std_msgs__msg__Float64MultiArray__init(&answer);
    rosidl_runtime_c__String__Sequence__init(&state.name, 3);
    const char *names[3] = {"joint1", "joint2", "joint3"};
    for (int j = 0; j < 3; j++)
        rosidl_runtime_c__String__assign(&state.name.data[j], names[j]);
    rosidl_runtime_c__double__Sequence__init(&state.position, 3);
    rosidl_runtime_c__double__Sequence__init(&state.velocity, 3);
    if (getenv("FLOOR_RCL_Q") != NULL &&
        sscanf(getenv("FLOOR_RCL_Q"), "%lf,%lf,%lf", &state.position.data[0],
               &state.position.data[1], &state.position.data[2]) != 3) {
        fprintf(stderr, "floor_rcl: FLOOR_RCL_Q must be three numbers a,b,c, got '%s'\n",
                getenv("FLOOR_RCL_Q"));
        return 2;
    }
    rosidl_runtime_c__double__Sequence__init(&answer.data, 3);

    rcl_wait_set_t ws = rcl_get_zero_initialized_wait_set();
    CHECK(rcl_wait_set_init(&ws, 1, 0, 0, 0, 0, 0, &ctx, alloc));

    if (!plant) {                                 /* the echo: answer each state */
        printf("floor_rcl echo: ready\n");
        fflush(stdout);
        while (!stop_asked) {
            CHECK(rcl_wait_set_clear(&ws));
            CHECK(rcl_wait_set_add_subscription(&ws, &sub, NULL));
            rcl_ret_t r = rcl_wait(&ws, 100000000LL);
            if (r == RCL_RET_TIMEOUT)
                continue;
            if (r != RCL_RET_OK)
                break;
            rmw_message_info_t info;
            while (rcl_take(&sub, &state, &info, NULL) == RCL_RET_OK)
                (void)rcl_publish(&pub, &answer, NULL);
        }
    } else {                                      /* the plant: a 1 kHz tick */
        /* wait for the echo to match both ways, then 0.5 s, as floor_plant.py */
        for (;;) {
            size_t subs = 0, pubs = 0;
            (void)rcl_publisher_get_subscription_count(&pub, &subs);
            (void)rcl_subscription_get_publisher_count(&sub, &pubs);
            if ((subs >= 1 && pubs >= 1) || stop_asked)
                break;
            struct timespec d = {0, 50000000};
            nanosleep(&d, NULL);
        }
        struct timespec d = {0, 500000000};
        nanosleep(&d, NULL);
        size_t cap = (size_t)(seconds * 1000.0) + 16;
        long long *per = calloc(cap, sizeof *per), *gaps = calloc(cap * 4, sizeof *gaps);
        if (per == NULL || gaps == NULL)
            return 1;
        long long ticks = 0, late = 0, missing = 0, answers = 0, stale = 0;
        size_t nper = 0, ngaps = 0;
        int fresh = 0, any = 0;
        FILE *late_log = getenv("FLOOR_RCL_LATE_LOG") ? fopen(getenv("FLOOR_RCL_LATE_LOG"), "w")
                                                      : NULL;
        long long start = now_ns(), last_tick = 0, last_answer = 0;
        long long next = start + 1000000LL;
        /* the loop of plant_rt.c's realtime mode: wait on the wait set until SLACK before the
         * tick, sleep to the deadline, take what came (it answers this interval), tick; a
         * deadline already past is not caught up */
        while (!stop_asked) {
            long long t = now_ns();
            int got = 0;
            if (t < next - SLACK_NS) {
                CHECK(rcl_wait_set_clear(&ws));
                CHECK(rcl_wait_set_add_subscription(&ws, &sub, NULL));
                rcl_ret_t r = rcl_wait(&ws, next - SLACK_NS - t);
                if (r != RCL_RET_OK && r != RCL_RET_TIMEOUT)
                    break;
                if (r == RCL_RET_TIMEOUT)
                    rcl_reset_error();
                got = take_all(&sub, &answer);
            } else {
                struct timespec ts = {(time_t)(next / 1000000000LL), (long)(next % 1000000000LL)};
                while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {}
                got = take_all(&sub, &answer);
            }
            for (int k = 0; k < got; k++) {
                long long ta = now_ns();
                if (last_answer && ngaps < cap * 4)
                    gaps[ngaps++] = ta - last_answer;
                last_answer = ta;
                if (fresh) {
                    stale++;
                } else {
                    fresh = any = 1;
                    answers++;
                }
            }
            if (t < next - SLACK_NS)
                continue;
            t = now_ns();
            if (t - start >= (long long)(seconds * 1e9))
                break;
            if (last_tick && nper < cap)
                per[nper++] = t - last_tick;
            last_tick = t;
            if (ticks > 0 && !fresh) {
                if (any)
                    late++;
                else
                    missing++;
                if (late_log != NULL)           /* FLOOR_RCL_LATE_LOG: when, for a profile */
                    fprintf(late_log, "%lld %.6f\n", ticks, (double)(t - start) * 1e-9);
            }
            ticks++;
            fresh = 0;
            state.header.stamp.sec = (int32_t)(t / 1000000000LL);
            state.header.stamp.nanosec = (uint32_t)(t % 1000000000LL);
            (void)rcl_publish(&pub, &state, NULL);
            next += 1000000LL;
            if (next < t)                       /* fell behind: do not try to catch up */
                next = t + 1000000LL;
        }
        long long steps = ticks > 1 ? ticks - 1 : 1;
        double p50 = pct_ms(per, nper, 0.5), p99 = pct_ms(per, nper, 0.99),
               pmax = nper ? (double)per[nper - 1] / 1e6 : 0.0;
        double g99 = pct_ms(gaps, ngaps, 0.99), gmax = ngaps ? (double)gaps[ngaps - 1] / 1e6 : 0.0;
        printf("floor summary: {\"ticks\": %lld, \"late\": %lld, \"missing\": %lld, "
               "\"answers\": %lld, \"stale_answers\": %lld, \"late_or_missing_percent\": %.6f, "
               "\"period_median_ms\": %.6f, \"period_p99_ms\": %.6f, \"period_max_ms\": %.6f, "
               "\"command_gap_p99_ms\": %.6f, \"command_gap_max_ms\": %.6f}\n",
               ticks, late, missing, answers, stale, 100.0 * (double)(late + missing) / steps,
               p50, p99, pmax, g99, gmax);
        fflush(stdout);
        if (late_log != NULL)
            fclose(late_log);
        free(per);
        free(gaps);
    }
    (void)rcl_wait_set_fini(&ws);
    (void)rcl_subscription_fini(&sub, &node);
    (void)rcl_publisher_fini(&pub, &node);
    close_node(&ctx, &node);
    return 0;
}
