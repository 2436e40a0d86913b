// Where the guest loses its vCPUs, and who is told. One thread per core spins on CLOCK_MONOTONIC at SCHED_FIFO
// for the given seconds; each jump between two reads longer than the threshold is a gap. For every gap the
// thread also reads its own CPU time (CLOCK_THREAD_CPUTIME_ID): a gap the guest knows as steal is not charged to
// the thread, one it does not know is. Afterwards it prints, per core, the gaps and how many of them were
// charged to the spinning thread, and how many of the gaps of the first core overlapped a gap of another.
//
//   gcc -O2 -pthread -o /tmp/vcpu_gaps tools/vcpu_gaps.c && /tmp/vcpu_gaps 8 30 0 1
//
// (seconds, threshold in us, cores). Both cores spin at once: the machine is busy for the whole run. Needs root
// for SCHED_FIFO, and `sched_rt_runtime_us` of -1 or of the whole period, or RT throttling cuts each thread off
// for 50 ms a second (those cut-offs then show as gaps).
#define _GNU_SOURCE
#include <pthread.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define MAX_CORES 8
#define MAX_GAPS 200000

struct gap {
    uint64_t start_ns, wall_ns, cpu_ns;
};

struct spinner {
    int core;
    uint64_t duration_ns, threshold_ns;
    struct gap *gaps;
    size_t n_gaps;
    int fifo_denied;
};

static uint64_t read_ns(clockid_t clock) {
    struct timespec t;
    clock_gettime(clock, &t);
    return (uint64_t)t.tv_sec * 1000000000ull + (uint64_t)t.tv_nsec;
}

static void *spin(void *arg) {
    struct spinner *s = arg;
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(s->core, &set);
    sched_setaffinity(0, sizeof set, &set);
    struct sched_param param = {.sched_priority = 50};
    s->fifo_denied = sched_setscheduler(0, SCHED_FIFO, &param) != 0;
    uint64_t start = read_ns(CLOCK_MONOTONIC), last = start, last_cpu = read_ns(CLOCK_THREAD_CPUTIME_ID);
    while (last - start < s->duration_ns) {
        uint64_t now = read_ns(CLOCK_MONOTONIC);
        if (now - last > s->threshold_ns) {
            // The CPU time is read only after a gap: the clock reads in between cost no system call, so the CPU
            // time charged over the whole stretch since the previous gap includes the spinning before this one.
            uint64_t cpu = read_ns(CLOCK_THREAD_CPUTIME_ID);
            uint64_t spun = last - (s->n_gaps ? s->gaps[s->n_gaps - 1].start_ns + s->gaps[s->n_gaps - 1].wall_ns : start);
            uint64_t charged = cpu - last_cpu;
            if (s->n_gaps < MAX_GAPS) {
                s->gaps[s->n_gaps++] = (struct gap){last, now - last, charged > spun ? charged - spun : 0};
            }
            last_cpu = read_ns(CLOCK_THREAD_CPUTIME_ID);
            now = read_ns(CLOCK_MONOTONIC);
        }
        last = now;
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
        spinners[i] = (struct spinner){atoi(argv[3 + i]), (uint64_t)(seconds * 1e9), (uint64_t)(threshold_us * 1e3),
                                       calloc(MAX_GAPS, sizeof(struct gap)), 0, 0};
        pthread_create(&threads[i], NULL, spin, &spinners[i]);
    }
    for (int i = 0; i < n; i++) pthread_join(threads[i], NULL);
    for (int i = 0; i < n; i++) {
        struct spinner *s = &spinners[i];
        size_t charged = 0;
        double lost = 0;
        for (size_t g = 0; g < s->n_gaps; g++) {
            lost += s->gaps[g].wall_ns;
            // Charged: the thread was billed at least half the gap as its own CPU time.
            charged += 2 * s->gaps[g].cpu_ns >= s->gaps[g].wall_ns;
        }
        printf("core %d: %zu gaps of %.0f us or more, %.1f ms in all; %zu charged to the spinning thread as its own "
               "CPU time, %zu not (steal)%s\n",
               s->core, s->n_gaps, threshold_us, lost / 1e6, charged, s->n_gaps - charged,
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
