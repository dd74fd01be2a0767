/*
 * control_loop.c: the HD-VPD runtime in a fixed-period robot control loop, through
 * the C ABI (include/hdvpd.h) and the static library.
 *
 * Every period (default 500 ms = 2 Hz): take the two cameras' newest frames, encode
 * them into the latest particle state, run one dynamics step from the previous and
 * latest states, and account for the deadline. After the warm-up iterations it
 * measures per-iteration latency (from the scheduled release to the step's end:
 * p50 / p99 / max and a histogram), deadline misses, page faults (getrusage, whole
 * process: the library's workers included) and the library's heap allocations.
 * The last line printed is one JSON object.
 *
 * Defaults: the shipped trained weights, 2048 particles (the model's own count), two
 * 120×160 cameras (the size it was trained on), 2 threads, f32.
 *
 * Frames: synthetic RGB-D views of a table-top scene (hdvpd_synthetic_view), copied
 * into the input buffers each period as a camera driver would; skeletons: synthetic,
 * new each period.
 *
 * --plan-candidates M [--plan-horizon H] [--plan-deadline-ms D] adds a short plan
 * evaluation to every iteration (hdvpd_planner_*): M synthetic candidate plans of H
 * steps (default 3) from the newest encoded pair, scored by a push cost on the
 * particles within 10 cm of particle 0, optionally under a deadline of D ms; the
 * iteration's latency then includes it, and the JSON line reports its own p50 / max
 * and the fewest candidates evaluated in one iteration.
 *
 * --co-runner [K] forks a process with K threads (default: one per online CPU)
 * that spin on a 32 MiB buffer beside the loop, to show the worst case under
 * interference. --mlock locks the process's memory (mlockall) after set-up.
 * --pin pins the loop's thread to CPU 0 and every pool's workers to CPUs 1, 2, ...
 * (worker k on CPU k mod the CPUs online: hdvpd_*_pin_workers with no list).
 *
 * Build and run: bash examples/c/run.sh [ARGS] (after cargo build --release -p
 * hdvpd-capi; run.sh does that build too).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "hdvpd.h"

#define CAMERAS 2
#define SKELETON_FLOATS (HDVPD_SKELETON_STEPS * HDVPD_SKELETON_POINTS * 3)

struct options {
    const char *weights;
    int iterations;
    int warmup;
    double period_ms;
    size_t particles; /* 0: the model's own count */
    size_t height, width, threads;
    int precision;
    int co_runner; /* hog threads; 0: none */
    int mlock;
    int pin;
    uint64_t seed;
    size_t plan_candidates; /* 0: no plan evaluation */
    size_t plan_horizon;
    double plan_deadline_ms; /* < 0: none */
};

static void usage(const char *argv0) {
    fprintf(stderr,
            "usage: %s [--weights PATH] [--iterations N] [--warmup N] [--period-ms MS]\n"
            "          [--particles N] [--height H] [--width W] [--threads T]\n"
            "          [--precision f32|bf16] [--co-runner [K]] [--mlock] [--pin] [--seed S]\n"
            "          [--plan-candidates M] [--plan-horizon H] [--plan-deadline-ms D]\n",
            argv0);
    exit(2);
}

static int check(HdvpdStatus s, const char *what) {
    if (s != HDVPD_STATUS_OK) {
        fprintf(stderr, "control_loop: %s failed (status %d): %s\n", what, (int)s, hdvpd_last_error());
        exit(1);
    }
    return 0;
}

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}

static struct timespec to_timespec(double ms) {
    struct timespec t;
    t.tv_sec = (time_t)(ms / 1e3);
    t.tv_nsec = (long)((ms - t.tv_sec * 1e3) * 1e6);
    if (t.tv_nsec >= 1000000000L) {
        t.tv_sec += 1;
        t.tv_nsec -= 1000000000L;
    }
    return t;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* Nearest-rank percentile of sorted values. */
static double percentile(const double *sorted, int n, double q) {
    int i = (int)(q * n + 0.999999) - 1;
    if (i < 0) i = 0;
    if (i >= n) i = n - 1;
    return sorted[i];
}

/* The co-runner: threads that stream over a buffer much larger than the caches. */
static void *hog(void *arg) {
    (void)arg;
    size_t n = (32u << 20) / sizeof(double);
    volatile double *buf = malloc(n * sizeof(double));
    if (!buf) return NULL;
    for (size_t i = 0;; i = (i + 8) % n) buf[i] = buf[i] * 1.0000001 + 1.0;
    return NULL;
}

static pid_t start_co_runner(int threads) {
    pid_t pid = fork();
    if (pid < 0) {
        perror("control_loop: fork");
        exit(1);
    }
    if (pid == 0) {
        for (int i = 1; i < threads; i++) {
            pthread_t t;
            pthread_create(&t, NULL, hog, NULL);
        }
        hog(NULL);
        _exit(0);
    }
    return pid;
}

static void parse(int argc, char **argv, struct options *o) {
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
#define NEXT()            \
    do {                  \
        if (!v) usage(argv[0]); \
        i++;              \
    } while (0)
        if (!strcmp(a, "--weights")) { NEXT(); o->weights = v; }
        else if (!strcmp(a, "--iterations")) { NEXT(); o->iterations = atoi(v); }
        else if (!strcmp(a, "--warmup")) { NEXT(); o->warmup = atoi(v); }
        else if (!strcmp(a, "--period-ms")) { NEXT(); o->period_ms = atof(v); }
        else if (!strcmp(a, "--particles")) { NEXT(); o->particles = (size_t)strtoull(v, NULL, 10); }
        else if (!strcmp(a, "--height")) { NEXT(); o->height = (size_t)strtoull(v, NULL, 10); }
        else if (!strcmp(a, "--width")) { NEXT(); o->width = (size_t)strtoull(v, NULL, 10); }
        else if (!strcmp(a, "--threads")) { NEXT(); o->threads = (size_t)strtoull(v, NULL, 10); }
        else if (!strcmp(a, "--seed")) { NEXT(); o->seed = strtoull(v, NULL, 10); }
        else if (!strcmp(a, "--plan-candidates")) { NEXT(); o->plan_candidates = (size_t)strtoull(v, NULL, 10); }
        else if (!strcmp(a, "--plan-horizon")) { NEXT(); o->plan_horizon = (size_t)strtoull(v, NULL, 10); }
        else if (!strcmp(a, "--plan-deadline-ms")) { NEXT(); o->plan_deadline_ms = atof(v); }
        else if (!strcmp(a, "--precision")) {
            NEXT();
            if (!strcmp(v, "f32")) o->precision = HDVPD_PRECISION_F32;
            else if (!strcmp(v, "bf16")) o->precision = HDVPD_PRECISION_BF16;
            else usage(argv[0]);
        } else if (!strcmp(a, "--co-runner")) {
            long cpus = sysconf(_SC_NPROCESSORS_ONLN);
            o->co_runner = cpus > 0 ? (int)cpus : 1;
            if (v && v[0] >= '0' && v[0] <= '9') { o->co_runner = atoi(v); i++; }
        } else if (!strcmp(a, "--mlock")) o->mlock = 1;
        else if (!strcmp(a, "--pin")) o->pin = 1;
        else usage(argv[0]);
#undef NEXT
    }
    if (o->iterations < 1 || o->warmup < 0 || !(o->period_ms > 0) || o->plan_horizon < 1) usage(argv[0]);
}

int main(int argc, char **argv) {
    struct options o = {
        .weights = "weights/mujoco-small-interlacer.safetensors",
        .iterations = 60,
        .warmup = 3,
        .period_ms = 500.0,
        .particles = 0,
        .height = 120, /* the shipped model's cameras (data/sample episodes) */
        .width = 160,
        .threads = 2,
        .precision = HDVPD_PRECISION_F32,
        .co_runner = 0,
        .mlock = 0,
        .pin = 0,
        .seed = 1,
        .plan_candidates = 0,
        .plan_horizon = 3,
        .plan_deadline_ms = -1.0,
    };
    parse(argc, argv, &o);
    if (hdvpd_abi_version() != HDVPD_ABI_VERSION) {
        fprintf(stderr, "control_loop: header ABI %u, library ABI %u\n", HDVPD_ABI_VERSION,
                hdvpd_abi_version());
        return 1;
    }
    /* Fork before the library starts any thread. */
    pid_t hog_pid = o.co_runner > 0 ? start_co_runner(o.co_runner) : 0;

    /* Set-up: every allocation of the library happens here. */
    HdvpdWeights *w = NULL;
    check(hdvpd_weights_load(o.weights, &w), "hdvpd_weights_load");
    HdvpdModelInfo info;
    check(hdvpd_weights_info(w, &info), "hdvpd_weights_info");
    size_t n = o.particles ? o.particles : info.particles, f = info.feature_dim;
    HdvpdEncoder *enc = NULL;
    HdvpdRuntime *rt = NULL;
    check(hdvpd_encoder_create(w, o.height, o.width, CAMERAS, n, o.threads, o.precision, &enc),
          "hdvpd_encoder_create");
    check(hdvpd_runtime_create(w, n, o.threads, o.precision, &rt), "hdvpd_runtime_create");
    HdvpdPlanner *planner = NULL;
    size_t m_plans = o.plan_candidates, h_plans = o.plan_horizon;
    size_t plan_floats = m_plans * h_plans * HDVPD_SKELETON_POINTS * 3;
    float *plans = NULL, *plan_costs = NULL;
    uint32_t *plan_ranking = NULL;
    if (m_plans > 0) {
        check(hdvpd_planner_create(w, n, m_plans, h_plans, o.threads, o.precision, &planner),
              "hdvpd_planner_create");
        plans = malloc(plan_floats * sizeof(float));
        plan_costs = malloc(m_plans * sizeof(float));
        plan_ranking = malloc(m_plans * sizeof(uint32_t));
        if (!plans || !plan_costs || !plan_ranking) return 1;
    }
    hdvpd_weights_free(w); /* the handles keep what they need */
    if (o.pin) {
        /* The loop's thread (pool thread 0 of every call) on CPU 0, workers on 1, 2, ... */
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(0, &set);
        int rc = pthread_setaffinity_np(pthread_self(), sizeof set, &set);
        if (rc != 0) {
            fprintf(stderr, "control_loop: pthread_setaffinity_np: %s\n", strerror(rc));
            return 1;
        }
        check(hdvpd_encoder_pin_workers(enc, NULL, 0), "hdvpd_encoder_pin_workers");
        check(hdvpd_runtime_pin_workers(rt, NULL, 0), "hdvpd_runtime_pin_workers");
        if (planner) check(hdvpd_planner_pin_workers(planner, NULL, 0), "hdvpd_planner_pin_workers");
    }

    size_t px = o.height * o.width;
    uint8_t *frames_rgb[CAMERAS], *rgb[CAMERAS];
    float *frames_depth[CAMERAS], *depth[CAMERAS];
    HdvpdObservation obs[CAMERAS];
    for (int c = 0; c < CAMERAS; c++) {
        frames_rgb[c] = malloc(px * 3);
        rgb[c] = malloc(px * 3);
        frames_depth[c] = malloc(px * sizeof(float));
        depth[c] = malloc(px * sizeof(float));
        if (!frames_rgb[c] || !rgb[c] || !frames_depth[c] || !depth[c]) return 1;
        HdvpdCamera cam;
        check(hdvpd_synthetic_view((size_t)c, o.height, o.width, &cam, frames_rgb[c], px * 3,
                                   frames_depth[c], px),
              "hdvpd_synthetic_view");
        obs[c] = (HdvpdObservation){.camera = cam, .rgb = rgb[c], .rgb_len = px * 3,
                                    .depth_m = depth[c], .depth_mm = NULL, .depth_len = px};
    }
    float *xs[3], *fs[3];
    for (int s = 0; s < 3; s++) {
        xs[s] = calloc(n * 3, sizeof(float));
        fs[s] = calloc(n * f, sizeof(float));
        if (!xs[s] || !fs[s]) return 1;
    }
    int prev = 0, last = 1, next = 2;
    float skeletons[SKELETON_FLOATS];
    int total = o.warmup + o.iterations;
    double *lat = calloc((size_t)total, sizeof(double));
    double *enc_ms = calloc((size_t)total, sizeof(double));
    double *step_ms = calloc((size_t)total, sizeof(double));
    double *plan_ms = calloc((size_t)total, sizeof(double));
    if (!lat || !enc_ms || !step_ms || !plan_ms) return 1;
    size_t plan_evaluated_min = m_plans;
    for (int c = 0; c < CAMERAS; c++) {
        memcpy(rgb[c], frames_rgb[c], px * 3);
        memcpy(depth[c], frames_depth[c], px * sizeof(float));
    }
    /* The previous state starts as an encode of the first frames. */
    check(hdvpd_encode(enc, obs, CAMERAS, o.seed,
                       (HdvpdStateOut){xs[prev], n * 3, fs[prev], n * f}),
          "hdvpd_encode");
    int locked = 0;
    if (o.mlock) {
        locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
        if (!locked) fprintf(stderr, "control_loop: mlockall: %s (going on unlocked)\n", strerror(errno));
    }

    struct rusage ru0, ru1;
    uint64_t a0 = 0, a1 = 0;
    int misses = 0, skipped = 0, allocs_known = 1;
    double release = now_ms() + o.period_ms;
    for (int i = 0; i < total; i++) {
        if (i == o.warmup) {
            getrusage(RUSAGE_SELF, &ru0);
            allocs_known = hdvpd_allocation_count(&a0) == HDVPD_STATUS_OK;
            misses = 0;
            skipped = 0;
            plan_evaluated_min = m_plans;
        }
        struct timespec t = to_timespec(release);
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL) == EINTR) {
        }
        /* The camera driver's new frames land in the input buffers. */
        for (int c = 0; c < CAMERAS; c++) {
            memcpy(rgb[c], frames_rgb[c], px * 3);
            memcpy(depth[c], frames_depth[c], px * sizeof(float));
        }
        check(hdvpd_synthetic_skeletons(o.seed + (uint64_t)i, skeletons, SKELETON_FLOATS),
              "hdvpd_synthetic_skeletons");
        double t0 = now_ms();
        check(hdvpd_encode(enc, obs, CAMERAS, o.seed + 10 + (uint64_t)i,
                           (HdvpdStateOut){xs[last], n * 3, fs[last], n * f}),
              "hdvpd_encode");
        double t1 = now_ms();
        check(hdvpd_runtime_step(rt, (HdvpdStateIn){xs[prev], n * 3, fs[prev], n * f},
                                 (HdvpdStateIn){xs[last], n * 3, fs[last], n * f}, skeletons,
                                 SKELETON_FLOATS, o.seed + 100 + (uint64_t)i,
                                 (HdvpdStateOut){xs[next], n * 3, fs[next], n * f}),
              "hdvpd_runtime_step");
        double t2 = now_ms();
        if (planner) {
            /* M candidate plans from the newest encoded pair (T−2, T−1 and their
               skeletons), a push of the particles near particle 0 by 5 cm along +y. */
            check(hdvpd_synthetic_skeletons(o.seed + 1000 + (uint64_t)i, plans, plan_floats),
                  "hdvpd_synthetic_skeletons");
            check(hdvpd_planner_set_state(planner, (HdvpdStateIn){xs[prev], n * 3, fs[prev], n * f},
                                          (HdvpdStateIn){xs[last], n * 3, fs[last], n * f}, skeletons,
                                          2 * HDVPD_SKELETON_POINTS * 3),
                  "hdvpd_planner_set_state");
            const float *p0 = xs[last];
            HdvpdPlanCost cost = {
                .kind = HDVPD_COST_KIND_PUSH,
                .region = {.kind = HDVPD_REGION_KIND_SPHERE, .center = {p0[0], p0[1], p0[2]}, .radius = 0.1f},
                .axis = {0.0f, 1.0f, 0.0f},
                .goal = 0.05f,
            };
            HdvpdPlanSummary summary;
            check(hdvpd_planner_evaluate(planner, plans, plan_floats, m_plans, h_plans, &cost,
                                         o.seed + 2000 + (uint64_t)i, o.plan_deadline_ms, plan_costs,
                                         m_plans, plan_ranking, m_plans, &summary),
                  "hdvpd_planner_evaluate");
            if (summary.evaluated < plan_evaluated_min) plan_evaluated_min = summary.evaluated;
        }
        double t3 = now_ms();
        /* The latest state becomes previous. */
        int tmp = prev;
        prev = last;
        last = tmp;
        (void)next;
        lat[i] = t3 - release;
        enc_ms[i] = t1 - t0;
        step_ms[i] = t2 - t1;
        plan_ms[i] = t3 - t2;
        /* A miss: the work ended after this period's deadline (release + period).
           The next release is the next period boundary still ahead (missed ones are
           skipped, not queued). */
        release += o.period_ms;
        if (t3 > release) misses++;
        while (t3 > release) {
            skipped++;
            release += o.period_ms;
        }
    }
    getrusage(RUSAGE_SELF, &ru1);
    if (allocs_known) allocs_known = hdvpd_allocation_count(&a1) == HDVPD_STATUS_OK;
    if (hog_pid > 0) {
        kill(hog_pid, SIGKILL);
        waitpid(hog_pid, NULL, 0);
    }

    int m = o.iterations;
    double *l = lat + o.warmup, *e = enc_ms + o.warmup, *s = step_ms + o.warmup, *pl = plan_ms + o.warmup;
    qsort(pl, (size_t)m, sizeof(double), cmp_double);
    qsort(l, (size_t)m, sizeof(double), cmp_double);
    qsort(e, (size_t)m, sizeof(double), cmp_double);
    qsort(s, (size_t)m, sizeof(double), cmp_double);
    double p50 = percentile(l, m, 0.50), p99 = percentile(l, m, 0.99), max = l[m - 1];
    printf("control loop: hdvpd %s, %zu particles, %d cameras %zux%zu, %zu threads, period %.0f ms%s\n",
           hdvpd_version(), n, CAMERAS, o.height, o.width, o.threads, o.period_ms,
           o.co_runner ? " (co-runner on)" : "");
    printf("latency from release (ms), %d iterations after %d warm-up:\n", m, o.warmup);
    /* Histogram: 10 bins from 0 to the larger of max and the period. */
    double top = max > o.period_ms ? max : o.period_ms;
    int bins[10] = {0};
    for (int i = 0; i < m; i++) {
        int b = (int)(l[i] / top * 10);
        bins[b > 9 ? 9 : b]++;
    }
    for (int b = 0; b < 10; b++) {
        printf("  %7.1f-%7.1f %5d ", top * b / 10, top * (b + 1) / 10, bins[b]);
        for (int k = 0; k < bins[b] * 50 / m; k++) putchar('#');
        putchar('\n');
    }
    printf("  p50 %.1f  p99 %.1f  max %.1f  (encode p50 %.1f, step p50 %.1f); %d deadline misses (%d periods skipped)\n",
           p50, p99, max, percentile(e, m, 0.5), percentile(s, m, 0.5), misses, skipped);
    char plan_json[160];
    if (planner) {
        printf("  plan evaluation (%zu candidates x %zu steps): p50 %.1f  max %.1f ms, fewest evaluated %zu\n",
               m_plans, h_plans, percentile(pl, m, 0.5), pl[m - 1], plan_evaluated_min);
        snprintf(plan_json, sizeof plan_json, "%.2f, \"plan_max_ms\": %.2f, \"plan_evaluated_min\": %zu",
                 percentile(pl, m, 0.5), pl[m - 1], plan_evaluated_min);
    } else {
        snprintf(plan_json, sizeof plan_json, "null, \"plan_max_ms\": null, \"plan_evaluated_min\": null");
    }
    long minor = ru1.ru_minflt - ru0.ru_minflt, major = ru1.ru_majflt - ru0.ru_majflt;
    char allocs[32];
    if (allocs_known)
        snprintf(allocs, sizeof allocs, "%g", (double)(a1 - a0) / m);
    else
        snprintf(allocs, sizeof allocs, "null");
    printf("{\"iterations\": %d, \"period_ms\": %g, \"particles\": %zu, \"cameras\": %d, \"height\": %zu, "
           "\"width\": %zu, \"threads\": %zu, \"precision\": \"%s\", \"p50_ms\": %.2f, \"p99_ms\": %.2f, "
           "\"max_ms\": %.2f, \"encode_p50_ms\": %.2f, \"step_p50_ms\": %.2f, \"deadline_misses\": %d, "
           "\"skipped_periods\": %d, "
           "\"allocs_per_iteration\": %s, \"minor_faults_per_iteration\": %g, "
           "\"major_faults_per_iteration\": %g, \"co_runner_threads\": %d, \"mlock\": %s, \"pin\": %s, "
           "\"plan_candidates\": %zu, \"plan_horizon\": %zu, \"plan_p50_ms\": %s}\n",
           m, o.period_ms, n, CAMERAS, o.height, o.width, o.threads,
           o.precision == HDVPD_PRECISION_BF16 ? "bf16" : "f32", p50, p99, max, percentile(e, m, 0.5),
           percentile(s, m, 0.5), misses, skipped, allocs, (double)minor / m, (double)major / m, o.co_runner,
           locked ? "true" : "false", o.pin ? "true" : "false", m_plans, planner ? h_plans : 0, plan_json);

    hdvpd_encoder_free(enc);
    hdvpd_runtime_free(rt);
    hdvpd_planner_free(planner);
    free(plans);
    free(plan_costs);
    free(plan_ranking);
    free(plan_ms);
    for (int c = 0; c < CAMERAS; c++) {
        free(frames_rgb[c]);
        free(rgb[c]);
        free(frames_depth[c]);
        free(depth[c]);
    }
    for (int k = 0; k < 3; k++) {
        free(xs[k]);
        free(fs[k]);
    }
    free(lat);
    free(enc_ms);
    free(step_ms);
    return 0;
}
