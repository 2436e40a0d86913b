// Where the guest loses its vCPUs, and who is told. One thread per core spins on CLOCK_MONOTONIC at SCHED_FIFO
// for the given seconds; a jump of at least the threshold between two reads is a gap. Around every read the
// thread also reads its own CPU time (CLOCK_THREAD_CPUTIME_ID) and its count of involuntary context switches, so
// each gap falls in one of three kinds:
//   preempted  the guest switched to another of its tasks (the count went up): the guest's own doing;
//   charged    the guest billed at least half the gap to the spinning thread as its CPU time: time the guest did
//              not account as steal (the host took the vCPU without telling it, or the guest handled an
//              interrupt there: on a kernel without CONFIG_IRQ_TIME_ACCOUNTING interrupt time is billed to the
//              task it interrupts);
//   steal      neither: the guest accounted the time as steal, the host having told it.
// Afterwards it prints, per core, the gaps of each kind, and how many of the first core's gaps overlapped a gap
// of each other core.
//
//   gcc -O2 -pthread -o /tmp/vcpu_gaps tools/vcpu_gaps.c && /tmp/vcpu_gaps 8 50 1 0
//
// (seconds, threshold in us, cores). All the cores given spin at once: the machine is that busy for the whole
// run. A read takes about 1 us here (two system calls), far below a threshold of tens of us. Needs root for
// SCHED_FIFO. A spinning SCHED_FIFO thread still yields to RT throttling (`sched_rt_runtime_us`) and, on recent
// kernels, to the fair server's share for ordinary tasks: those gaps show as preempted.
#define _GNU_SOURCE
#include <pthread.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/resource.h>
#include <time.h>

#define MAX_CORES 8
#define MAX_GAPS 200000

struct gap {
    uint64_t start_ns, wall_ns, cpu_ns;
    int preempted;
};

struct spinner {
    int core;
    uint64_t duration_ns, threshold_ns;
    struct gap *gaps;
    size_t n_gaps;
    int fifo_denied, pin_denied;
};

static uint64_t read_ns(clockid_t clock) {
    struct timespec t;
    clock_gettime(clock, &t);
    return (uint64_t)t.tv_sec * 1000000000ull + (uint64_t)t.tv_nsec;
}

static long involuntary_switches(void) {
    struct rusage usage;
    getrusage(RUSAGE_THREAD, &usage);
    return usage.ru_nivcsw;
}

static void *spin(void *arg) {
    struct spinner *s = arg;
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(s->core, &set);
    if (sched_setaffinity(0, sizeof set, &set) != 0) {
        s->pin_denied = 1;
        return NULL;
    }
    struct sched_param param = {.sched_priority = 50};
    s->fifo_denied = sched_setscheduler(0, SCHED_FIFO, &param) != 0;
    uint64_t start = read_ns(CLOCK_MONOTONIC), last = start, last_cpu = read_ns(CLOCK_THREAD_CPUTIME_ID);
    long last_switches = involuntary_switches();
    while (last - start < s->duration_ns) {
        uint64_t now = read_ns(CLOCK_MONOTONIC);
        uint64_t cpu = read_ns(CLOCK_THREAD_CPUTIME_ID);
        long switches = involuntary_switches();
        if (now - last >= s->threshold_ns && s->n_gaps < MAX_GAPS) {
            s->gaps[s->n_gaps++] = (struct gap){last, now - last, cpu - last_cpu, switches != last_switches};
        }
        last = now;
        last_cpu = cpu;
        last_switches = switches;
    }
    return NULL;
}

int main(int argc, char **argv) {
    if (argc < 4) {
        fprintf(stderr, "usage: %s SECONDS THRESHOLD_US CORE [CORE...]\n", argv[0]);
        return 2;
    }
    double seconds = atof(argv[1]), threshold_us = atof(argv[2]);
    int n = argc - 3;
    if (seconds <= 0 || threshold_us <= 0 || n > MAX_CORES) {
        fprintf(stderr, "SECONDS and THRESHOLD_US must be positive, at most %d cores\n", MAX_CORES);
        return 2;
    }
    struct spinner spinners[MAX_CORES];
    pthread_t threads[MAX_CORES];
    for (int i = 0; i < n; i++) {
        spinners[i] = (struct spinner){.core = atoi(argv[3 + i]),
                                       .duration_ns = (uint64_t)(seconds * 1e9),
                                       .threshold_ns = (uint64_t)(threshold_us * 1e3),
                                       .gaps = calloc(MAX_GAPS, sizeof(struct gap))};
        pthread_create(&threads[i], NULL, spin, &spinners[i]);
    }
    for (int i = 0; i < n; i++) pthread_join(threads[i], NULL);
    for (int i = 0; i < n; i++) {
        struct spinner *s = &spinners[i];
        if (s->pin_denied) {
            fprintf(stderr, "core %d: the thread could not be pinned there\n", s->core);
            return 1;
        }
        size_t preempted = 0, charged = 0;
        double lost = 0;
        for (size_t g = 0; g < s->n_gaps; g++) {
            lost += (double)s->gaps[g].wall_ns;
            if (s->gaps[g].preempted) {
                preempted++;
            } else if (2 * s->gaps[g].cpu_ns >= s->gaps[g].wall_ns) {
                charged++;
            }
        }
        printf("core %d: %zu gaps of %.0f us or more, %.1f ms in all: %zu preempted, %zu charged, %zu steal%s\n",
               s->core, s->n_gaps, threshold_us, lost / 1e6, preempted, charged, s->n_gaps - preempted - charged,
               s->fifo_denied ? " [SCHED_FIFO denied]" : "");
    }
    for (int i = 1; i < n; i++) {
        size_t overlapping = 0;
        for (size_t a = 0; a < spinners[0].n_gaps; a++) {
            struct gap x = spinners[0].gaps[a];
            for (size_t b = 0; b < spinners[i].n_gaps; b++) {
                struct gap y = spinners[i].gaps[b];
                if (x.start_ns < y.start_ns + y.wall_ns && y.start_ns < x.start_ns + x.wall_ns) {
                    overlapping++;
                    break;
                }
            }
        }
        printf("core %d's gaps overlapping one of core %d: %zu of %zu\n", spinners[0].core, spinners[i].core,
               overlapping, spinners[0].n_gaps);
    }
    return 0;
}
