// What one hand-over between two processes on one core costs, by the kernel's wake-up mechanism. Two processes
// pinned to one core at SCHED_FIFO pass a token back and forth; each round trip is two hand-overs (two switches
// between processes). The mechanisms:
//   pipe               a blocking read(2) on a pipe; write(2) to wake the other side
//   eventfd + epoll    epoll_wait(2) on an eventfd, then read(2); write(2) to wake
//   unix dgram + epoll epoll_wait(2) on a unix datagram socket, then one recv(2); send(2) on a connected socket
//                      to wake: what an iceoryx2 0.10 event does on Linux
//   ... + drain        the same, plus the recv(2) that finds the socket empty (EAGAIN), as a listener that
//                      empties its socket does
//
//   gcc -O2 -o /tmp/handover_cost tools/handover_cost.c && /tmp/handover_cost 1 100000 3
//
// (core, round trips per measurement, rounds). Needs root for SCHED_FIFO; without it the figures are those of
// SCHED_OTHER. It makes two sockets in /tmp and removes them.
#define _GNU_SOURCE
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

static int core;
static long round_trips;

static uint64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint64_t)t.tv_sec * 1000000000ull + (uint64_t)t.tv_nsec;
}

// A set-up call that failed ends the program: a measurement on a broken descriptor would print nonsense.
static int checked(int result, const char *what) {
    if (result < 0) {
        perror(what);
        exit(1);
    }
    return result;
}

static void realtime(void) {
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(core, &set);
    checked(sched_setaffinity(0, sizeof set, &set), "pinning to the core");
    struct sched_param param = {.sched_priority = 50};
    if (sched_setscheduler(0, SCHED_FIFO, &param) != 0) perror("SCHED_FIFO (measuring at SCHED_OTHER)");
}

static int epoll_on(int fd) {
    int epoll = checked(epoll_create1(0), "epoll_create1");
    struct epoll_event event = {.events = EPOLLIN};
    checked(epoll_ctl(epoll, EPOLL_CTL_ADD, fd, &event), "epoll_ctl");
    return epoll;
}

enum mechanism { PIPE, EVENTFD, DGRAM, DGRAM_DRAIN };
static const char *const NAMES[] = {"pipe", "eventfd + epoll", "unix dgram + epoll", "unix dgram + epoll + drain"};

// One end: its own wait object `in` (with `epoll`, -1 for the pipe) and the other end's `out`.
struct end {
    int in, out, epoll;
};

static void wake(enum mechanism m, const struct end *e) {
    uint64_t one = 1;
    char token = 1;
    if (m == EVENTFD) {
        (void)!write(e->out, &one, sizeof one);
    } else if (m == PIPE) {
        (void)!write(e->out, &token, 1);
    } else {
        (void)!send(e->out, &token, 1, 0);
    }
}

static void wait_for(enum mechanism m, const struct end *e) {
    uint64_t value;
    char token;
    struct epoll_event event;
    if (m == PIPE) {
        (void)!read(e->in, &token, 1);
        return;
    }
    epoll_wait(e->epoll, &event, 1, -1);
    if (m == EVENTFD) {
        (void)!read(e->in, &value, sizeof value);
        return;
    }
    (void)!recv(e->in, &token, 1, MSG_DONTWAIT);
    if (m == DGRAM_DRAIN) (void)!recv(e->in, &token, 1, MSG_DONTWAIT);
}

static int dgram_socket(const char *path) {
    int fd = checked(socket(AF_UNIX, SOCK_DGRAM, 0), "socket");
    struct sockaddr_un address = {.sun_family = AF_UNIX};
    strncpy(address.sun_path, path, sizeof address.sun_path - 1);
    unlink(path);
    checked(bind(fd, (struct sockaddr *)&address, sizeof address), path);
    return fd;
}

static int dgram_connected_to(const char *path) {
    int fd = checked(socket(AF_UNIX, SOCK_DGRAM, 0), "socket");
    struct sockaddr_un address = {.sun_family = AF_UNIX};
    strncpy(address.sun_path, path, sizeof address.sun_path - 1);
    checked(connect(fd, (struct sockaddr *)&address, sizeof address), path);
    return fd;
}

// Closes what `e` owns. An eventfd end wakes the other through the other's own eventfd, which that end closes.
static void close_end(enum mechanism m, const struct end *e) {
    close(e->in);
    if (m != EVENTFD) close(e->out);
    if (e->epoll >= 0) close(e->epoll);
}

// Microseconds per round trip.
static double measure(enum mechanism m) {
    struct end a, b;
    char path_a[64], path_b[64];
    snprintf(path_a, sizeof path_a, "/tmp/handover-%d-a", getpid());
    snprintf(path_b, sizeof path_b, "/tmp/handover-%d-b", getpid());
    if (m == PIPE) {
        int to_b[2], to_a[2];
        checked(pipe(to_b), "pipe");
        checked(pipe(to_a), "pipe");
        a = (struct end){to_a[0], to_b[1], -1};
        b = (struct end){to_b[0], to_a[1], -1};
    } else if (m == EVENTFD) {
        int fa = checked(eventfd(0, 0), "eventfd"), fb = checked(eventfd(0, 0), "eventfd");
        a = (struct end){fa, fb, epoll_on(fa)};
        b = (struct end){fb, fa, epoll_on(fb)};
    } else {
        int fa = dgram_socket(path_a), fb = dgram_socket(path_b);
        a = (struct end){fa, dgram_connected_to(path_b), epoll_on(fa)};
        b = (struct end){fb, dgram_connected_to(path_a), epoll_on(fb)};
    }
    pid_t peer = checked(fork(), "fork");
    if (peer == 0) {
        realtime();
        for (long i = 0; i < round_trips; i++) {
            wait_for(m, &b);
            wake(m, &b);
        }
        _exit(0);
    }
    realtime();
    usleep(20000);
    uint64_t start = now_ns();
    for (long i = 0; i < round_trips; i++) {
        wake(m, &a);
        wait_for(m, &a);
    }
    uint64_t end = now_ns();
    waitpid(peer, NULL, 0);
    close_end(m, &a);
    close_end(m, &b);
    unlink(path_a);
    unlink(path_b);
    return (double)(end - start) / (double)round_trips / 1e3;
}

int main(int argc, char **argv) {
    if (argc < 4 || (core = atoi(argv[1])) < 0 || (round_trips = atol(argv[2])) <= 0 || atoi(argv[3]) <= 0) {
        fprintf(stderr, "usage: %s CORE ROUND_TRIPS ROUNDS\n", argv[0]);
        return 2;
    }
    int rounds = atoi(argv[3]);
    if (rounds > 100) rounds = 100;
    // The rounds interleave the mechanisms, so that the machine's drift over time falls on all of them alike.
    double us[4][100];
    for (int r = 0; r < rounds; r++)
        for (int m = PIPE; m <= DGRAM_DRAIN; m++) us[m][r] = measure(m);
    printf("us per round trip (two hand-overs), core %d, %ld round trips each, %d rounds\n", core, round_trips, rounds);
    for (int m = PIPE; m <= DGRAM_DRAIN; m++) {
        printf("  %-28s", NAMES[m]);
        for (int r = 0; r < rounds; r++) printf(" %6.2f", us[m][r]);
        printf("\n");
    }
    return 0;
}
