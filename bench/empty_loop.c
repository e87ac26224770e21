/* The empty 2 kHz loop in C: the host's floor beside bench_nodes' Python empty loop.
 *
 * The same schedule as hil.core.rt.Ticker: absolute deadlines every 0.5 ms, sleep (clock_nanosleep
 * TIMER_ABSTIME) to SPIN_US before each, spin the rest; whole periods missed are skipped, on
 * the original grid. SCHED_FIFO PRIORITY (when > 0 and permitted), pinned to CPU (when >= 0),
 * memory locked, and what hil.core.rt.configure_realtime sets besides: a 1 ns timer slack and, with
 * a priority, a zero wake-up latency target held on /dev/cpu_dma_latency (without it the CPU
 * idles in deep states between ticks and each wake-up pays their exit latency). Writes each tick's lateness (int64 ns, from the first deadline it missed, so a
 * skip counts as more than a period) to OUT and one line to stdout:
 * "ticks skipped scheduler". Build: gcc -O2 -o empty_loop empty_loop.c
 *
 *     empty_loop SECONDS CPU PRIORITY SPIN_US OUT
 */
#define _GNU_SOURCE
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <fcntl.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <time.h>
#include <unistd.h>

#define PERIOD_NS 500000LL

static int64_t now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec;
}

int main(int argc, char **argv)
{
    if (argc != 6) {
        fprintf(stderr, "usage: empty_loop SECONDS CPU PRIORITY SPIN_US OUT\n");
        return 2;
    }
    const long n = (long)(atof(argv[1]) * 1e9 / PERIOD_NS);
    const int cpu = atoi(argv[2]), priority = atoi(argv[3]);
    const int64_t spin = (int64_t)(atof(argv[4]) * 1e3);
    const char *sched = "SCHED_OTHER";
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        sched_setaffinity(0, sizeof set, &set);
    }
    if (priority > 0) {
        struct sched_param p = {.sched_priority = priority};
        if (sched_setscheduler(0, SCHED_FIFO, &p) == 0)
            sched = "SCHED_FIFO";
    }
    mlockall(MCL_CURRENT | MCL_FUTURE);
    prctl(PR_SET_TIMERSLACK, 1UL, 0UL, 0UL, 0UL);
    int latency_fd = -1;
    if (priority > 0 && (latency_fd = open("/dev/cpu_dma_latency", O_WRONLY)) >= 0) {
        const int32_t zero = 0;  /* held while the fd is open */
        if (write(latency_fd, &zero, sizeof zero) != (ssize_t)sizeof zero) {
            close(latency_fd);
            latency_fd = -1;
        }
    }
    int64_t *late = calloc((size_t)n, sizeof *late);
    if (!late)
        return 1;
    long skipped = 0;
    int64_t next = now_ns() + PERIOD_NS;
    for (long i = 0; i < n; i++) {
        int64_t t = now_ns(), k = 0;
        if (t >= next + PERIOD_NS) { /* whole periods missed: skip them, stay on the grid */
            k = (t - next) / PERIOD_NS;
            next += k * PERIOD_NS;
            skipped += k;
        }
        const int64_t wake = next - spin;
        struct timespec ts = {wake / 1000000000LL, wake % 1000000000LL};
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        while ((t = now_ns()) < next) {
        }
        late[i] = t - next + k * PERIOD_NS;  /* from the deadline first missed */
        next += PERIOD_NS;
    }
    FILE *f = fopen(argv[5], "wb");
    if (!f || fwrite(late, sizeof *late, (size_t)n, f) != (size_t)n)
        return 1;
    fclose(f);
    if (latency_fd >= 0)
        close(latency_fd);
    printf("%ld %ld %s\n", n, skipped, sched);
    return 0;
}
