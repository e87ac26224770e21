/* example_plant.c: a POSIX plant target for hydraulic-hil, written from docs/protocol.md.
 *
 * One thread, one tick every 0.5 ms on absolute deadlines (clock_nanosleep, TIMER_ABSTIME).
 * Each tick: poll every socket once (non-blocking), take the frames that arrived, apply the
 * newest accepted command (zero-order hold), run the watchdog and the ownership lapse, send a
 * STATE, integrate. The "cylinder" is an integrator x' = 0.25 u m/s clamped to [0, 0.2] m
 * (examples/integrator_driver.py). A real board puts its I/O where integrate() is.
 *
 * TCP server (--listen) or client (--connect). As a server it admits a connection to its one
 * peer slot only when it proves the key (a frame with a valid tag; without a key, a frame that
 * decodes); until then it sends it nothing. See targets/c/README.md for the options and the
 * --break switches, each of which disables one rule so that a conformance kit can be shown to
 * catch it.
 */
#if defined(__linux__) && !defined(HIL_POSIX_ONLY)
#define _GNU_SOURCE /* only for sched_setaffinity and CPU_SET (--cpu); the rest is POSIX */
#endif
#define _POSIX_C_SOURCE 200809L

#include "hil_wire.h"

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sched.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <time.h>
#include <unistd.h>
#if defined(__linux__) && !defined(HIL_POSIX_ONLY)
#include <sys/prctl.h>
#endif

#define NS 1000000000LL
#define PERIOD_NS 500000LL          /* 2 kHz, what HELLO announces */
#define GAIN_M_S 0.25               /* x' at u = 1 */
#define X_MIN 0.0
#define X_MAX 0.2
#define X_START 0.05
#define RING 16384                  /* STATEs an echo may refer to (8 s at 2 kHz) */
#define SEQ_IDS 64                  /* controller_ids whose last seq is remembered */
#define MAX_CANDIDATES 4
#define CANDIDATE_NS (2 * NS)       /* a candidate that proves nothing is closed after this */
#define IDLE_REPLACE_NS NS          /* a peer with no accepted COMMAND for this can be replaced */
#define SEND_TIMEOUT_NS (NS / 20)   /* a peer that leaves a frame's rest unsent is dropped */
#define CONNECT_TIMEOUT_NS NS
#define BACKOFF_MIN_NS (NS / 20)
#define BACKOFF_MAX_NS (2 * NS)
#define IN_SIZE 8192
#define OUT_SIZE 1024
#define READS_PER_TICK 8            /* bounded work per connection and tick */
#define ACCEPTS_PER_TICK 8

/* --- the --break switches --------------------------------------------------------------- */

enum {
    BRK_CRC = 1 << 0, BRK_AUTH = 1 << 1, BRK_SESSION = 1 << 2, BRK_FORGED_ECHO = 1 << 3,
    BRK_STALE_ECHO = 1 << 4, BRK_OWNER = 1 << 5, BRK_EARLY_CLAIM = 1 << 6, BRK_SEQ = 1 << 7,
    BRK_VALUE = 1 << 8, BRK_VERSION = 1 << 9, BRK_WATCHDOG = 1 << 10, BRK_ADMISSION = 1 << 11,
    BRK_FRAMING = 1 << 12, BRK_HELLO = 1 << 13, BRK_PERIOD = 1 << 14, BRK_APPLY = 1 << 15,
    BRK_LAPSE = 1 << 16, BRK_SIZE = 1 << 17, BRK_FLAGS = 1 << 18
};
static const char *const break_names[] = {
    "crc", "auth", "session", "forged-echo", "stale-echo", "owner", "early-claim", "seq",
    "value", "version", "watchdog", "admission", "framing", "hello", "period", "apply", "lapse",
    "size", "flags"};
#define N_BREAKS ((int)(sizeof break_names / sizeof break_names[0]))

/* --- rejection reasons: hil.protocol.wire's, then the plant's ------------------------------------- */

enum {
    R_STALE = HIL_ERR_CONFIG + 1, R_NOT_OWNER, R_EARLY_CLAIM, R_OUT_OF_ORDER, R_GARBAGE,
    R_UNEXPECTED_TYPE, R_COUNT
};

static const char *reason_name(int r)
{
    static const char *const mine[] = {"stale", "not_owner", "early_claim", "out_of_order",
                                       "garbage", "unexpected_type"};
    return r < R_STALE ? hil_reason(r) : mine[r - R_STALE];
}

/* --- options ---------------------------------------------------------------------------- */

typedef struct {
    const char *listen, *connect, *stats_json;
    uint8_t key[256];
    size_t key_len;
    double duration_s, watchdog_s, owner_lapse_s, echo_max_age_s;
    int rt_priority, cpu;
    double spin_us;
    unsigned breaks;
} options_t;

/* --- connections ------------------------------------------------------------------------ */

enum { FREE = 0, CANDIDATE, PEER };

typedef struct {
    int fd;
    int role;
    int64_t since_ns;        /* monotonic: accepted or connected */
    int64_t last_accept_ns;  /* monotonic: last accepted COMMAND (or admission) */
    int hello_sent;          /* the peer has had our HELLO (sent before its first STATE) */
    uint8_t in[IN_SIZE];
    size_t in_len;
    int in_garbage;          /* inside a run of garbage (counted once) */
    uint8_t out[OUT_SIZE];   /* the unsent rest of a frame: it goes before anything else */
    size_t out_len;
    int64_t out_since_ns;
} conn_t;

#define N_CONNS (MAX_CANDIDATES + 1)

/* --- statistics --------------------------------------------------------------------------- */

/* hil.core.rt.Histogram: 1 us bins below 10 ms, 1 ms bins below 10 s, one overflow bin. */
#define H_FINE 10000
#define H_COARSE 10000
typedef struct {
    uint64_t bins[H_FINE + H_COARSE + 1];
    uint64_t count;
    int64_t max_ns;
} histogram_t;

static void hist_add(histogram_t *h, int64_t ns)
{
    int64_t us = ns > 0 ? ns / 1000 : 0;
    int64_t i = us < H_FINE ? us : H_FINE + (us - H_FINE) / 1000;
    if (i > H_FINE + H_COARSE)
        i = H_FINE + H_COARSE;
    h->bins[i]++;
    h->count++;
    if (ns > h->max_ns)
        h->max_ns = ns;
}

/* The q-th percentile in us: the upper edge of its bin (hil.core.rt.Histogram.percentile_us). */
static double hist_percentile_us(const histogram_t *h, double q)
{
    double rank = q / 100.0 * (double)h->count;
    uint64_t seen = 0;
    int i;
    if (q >= 100)
        return (double)h->max_ns / 1e3;
    for (i = 0; i <= H_FINE + H_COARSE; i++) {
        seen += h->bins[i];
        if ((double)seen > rank)
            return i < H_FINE ? (double)(i + 1) : (double)(H_FINE + (i - H_FINE + 1) * 1000);
    }
    return (double)h->max_ns / 1e3;
}

typedef struct {
    uint64_t ticks, overruns, skipped, commands, accepted, watchdog_trips, owners;
    uint64_t rejected[R_COUNT];
    uint64_t rtt_n, refused, admitted, hellos, dropped;
    int64_t worst_late_ns;  /* from the deadline missed, before skipping to the grid */
    double rtt_sum_s;
    histogram_t lateness;
} stats_t;

/* --- the plant --------------------------------------------------------------------------- */

typedef struct {
    uint32_t id, seq;
    uint64_t used;  /* for least-recently-used replacement */
} id_entry_t;

typedef struct {
    options_t opt;
    uint32_t session;
    uint32_t state_seq, hello_seq;
    double x, u;
    uint32_t applied_seq;
    int tripped;
    int64_t last_accept_ns;   /* monotonic, any accepted command (or the start) */
    uint32_t owner;
    int released;             /* the plant has been released by an owner before */
    uint32_t release_seq;     /* the first STATE sent after the release */
    struct { uint32_t seq; int64_t stamp_ns; } ring[RING];
    struct { uint32_t id, seq; } seen[RING];  /* commands past P-20: a repeat gives no RTT */
    id_entry_t last_seq[SEQ_IDS];  /* the last seq accepted per controller_id */
    id_entry_t refused_ids[SEQ_IDS];  /* foreign ids already logged */
    uint64_t lru_clock;
    unsigned char version_logged[256];
    conn_t conns[N_CONNS];
    int listener;
    int pending;              /* client: connect in progress */
    int64_t pending_deadline_ns, next_attempt_ns, backoff_ns;
    struct sockaddr_storage addr;
    socklen_t addr_len;
    int64_t period_ns;
    uint64_t rng;
    /* this tick's newest accepted command */
    int have_newest;
    double newest_u;
    uint32_t newest_seq;
    stats_t stats;
} plant_t;

static volatile sig_atomic_t g_stop;
static plant_t g_plant;  /* static: the ring and the histogram are too big for a stack */

static void on_signal(int sig)
{
    (void)sig;
    g_stop = 1;
}

static void say(const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    fputs("c-plant: ", stderr);
    vfprintf(stderr, fmt, ap);
    fputc('\n', stderr);
    va_end(ap);
}

static int64_t clock_ns(clockid_t id)
{
    struct timespec t;
    clock_gettime(id, &t);
    return (int64_t)t.tv_sec * NS + t.tv_nsec;
}

static int64_t mono_ns(void) { return clock_ns(CLOCK_MONOTONIC); }
static int64_t wall_ns(void) { return clock_ns(CLOCK_REALTIME); }

static int broken(const plant_t *p, unsigned which) { return (p->opt.breaks & which) != 0; }

static int pow2(uint64_t n) { return n && !(n & (n - 1)); }

static void reject(plant_t *p, int reason)
{
    uint64_t n = ++p->stats.rejected[reason];
    if (pow2(n))  /* the 1st, 2nd, 4th, ... of each reason: counted, not spam */
        say("frame_rejected: %s (%llu so far)", reason_name(reason), (unsigned long long)n);
}

/* splitmix64, seeded from /dev/urandom: nonces need freshness, not secrecy */
static uint64_t rand64(plant_t *p)
{
    uint64_t z = (p->rng += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    return z ^ (z >> 31);
}

static int urandom(void *buf, size_t n)
{
    int fd = open("/dev/urandom", O_RDONLY);
    ssize_t r;
    if (fd < 0)
        return -1;
    r = read(fd, buf, n);
    close(fd);
    return r == (ssize_t)n ? 0 : -1;
}

/* --- the id tables (bounded, least recently used goes) --------------------------------- */

static id_entry_t *id_find(id_entry_t *table, uint32_t id)
{
    int i;
    for (i = 0; i < SEQ_IDS; i++)
        if (table[i].used && table[i].id == id)
            return &table[i];
    return NULL;
}

static id_entry_t *id_insert(plant_t *p, id_entry_t *table, uint32_t id)
{
    id_entry_t *e = id_find(table, id), *oldest = &table[0];
    int i;
    if (!e) {
        for (i = 0; i < SEQ_IDS; i++)
            if (table[i].used < oldest->used)
                oldest = &table[i];
        e = oldest;
        e->id = id;
        e->seq = 0;
    }
    e->used = ++p->lru_clock;
    return e;
}

/* --- sockets ---------------------------------------------------------------------------- */

static void conn_close(plant_t *p, conn_t *c, const char *why)
{
    (void)p;
    if (c->fd < 0)
        return;
    if (why)
        say("%s connection closed: %s", c->role == PEER ? "peer" : "candidate", why);
    close(c->fd);
    c->fd = -1;
    c->role = FREE;
    c->in_len = c->out_len = 0;
}

static conn_t *peer_of(plant_t *p)
{
    int i;
    for (i = 0; i < N_CONNS; i++)
        if (p->conns[i].fd >= 0 && p->conns[i].role == PEER)
            return &p->conns[i];
    return NULL;
}

static int tune(int fd)
{
    int one = 1;
    int fl = fcntl(fd, F_GETFL, 0);
    if (fl < 0 || fcntl(fd, F_SETFL, fl | O_NONBLOCK) < 0)
        return -1;
    return setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
}

/* One send per frame. When the socket buffer is full the rest is held and goes first next
 * time; meanwhile new frames are dropped; a peer that does not take it in time is dropped. */
static int conn_send(plant_t *p, conn_t *c, const uint8_t *data, size_t n)
{
    ssize_t r;
    if (c->fd < 0)
        return -1;
    if (c->out_len) {
        r = send(c->fd, c->out, c->out_len, MSG_NOSIGNAL);
        if (r < 0 && errno != EAGAIN && errno != EWOULDBLOCK) {
            conn_close(p, c, strerror(errno));
            return -1;
        }
        if (r > 0) {
            memmove(c->out, c->out + r, c->out_len - (size_t)r);
            c->out_len -= (size_t)r;
        }
        if (c->out_len) {
            if (mono_ns() - c->out_since_ns > SEND_TIMEOUT_NS)
                conn_close(p, c, "peer stopped reading");
            p->stats.dropped++;
            return -1;
        }
    }
    r = send(c->fd, data, n, MSG_NOSIGNAL);
    if (r < 0) {
        if (errno != EAGAIN && errno != EWOULDBLOCK) {
            conn_close(p, c, strerror(errno));
            return -1;
        }
        r = 0;
    }
    if ((size_t)r < n) {
        memcpy(c->out, data + r, n - (size_t)r);
        c->out_len = n - (size_t)r;
        c->out_since_ns = mono_ns();
    }
    return 0;
}

/* --- frames the plant sends -------------------------------------------------------------- */

static const uint8_t *key_of(const plant_t *p) { return p->opt.key_len ? p->opt.key : NULL; }

static void send_hello(plant_t *p, conn_t *c)
{
    hil_hello_t h;
    uint8_t out[HIL_HELLO_SIZE];
    if (broken(p, BRK_HELLO) || c == NULL || c->fd < 0)
        return;
    memset(&h, 0, sizeof h);
    p->hello_seq = hil_next_seq(p->hello_seq);  /* HELLO has its own counter */
    h.seq = p->hello_seq;
    h.session = p->session;
    h.stamp_ns = wall_ns();
    h.role = HIL_ROLE_PLANT;
    h.proto_min = h.proto_max = HIL_VERSION;
    h.period_ns = (uint32_t)PERIOD_NS;  /* also with --break period: the lie is the point */
    h.nonce = rand64(p);
    if (hil_encode_hello(&h, key_of(p), p->opt.key_len, out) == HIL_OK
        && conn_send(p, c, out, sizeof out) == 0) {
        c->hello_sent = 1;
        p->stats.hellos++;
    }
}

/* --- admission (TCP server) ----------------------------------------------------------- */

static hil_decode_opts_t decode_opts(const plant_t *p)
{
    hil_decode_opts_t o;
    memset(&o, 0, sizeof o);
    o.key = key_of(p);
    o.key_len = p->opt.key_len;
    o.verify = p->opt.key_len && !broken(p, BRK_AUTH);
    o.lax = (broken(p, BRK_CRC) ? HIL_LAX_CRC : 0u) | (broken(p, BRK_VERSION) ? HIL_LAX_VERSION : 0u)
            | (broken(p, BRK_VALUE) ? HIL_LAX_VALUE_U : 0u) | (broken(p, BRK_SIZE) ? HIL_LAX_SIZE : 0u)
            | (broken(p, BRK_FLAGS) ? HIL_LAX_FLAGS : 0u);
    return o;
}

/* Proof of key: a valid tag (with a key), else a frame that decodes or speaks another
 * version (which is answered and closed once admitted). Failures are counted by reason.
 * (The admission test keeps the tag check with --break auth, so that switch breaks P-14
 * alone; --break admission is P-27's.) */
static int proves(plant_t *p, const uint8_t *d, size_t n)
{
    hil_decode_opts_t o = decode_opts(p);
    hil_frame_t fr;
    int r;
    o.verify = p->opt.key_len != 0;  /* --break auth is the peer's commands only */
    if (o.verify && hil_authentic(d, n, o.key, o.key_len))
        return 1;
    r = hil_decode(d, n, &o, &fr);
    if (!o.verify && (r == HIL_OK || r == HIL_ERR_VERSION))
        return 1;
    reject(p, r == HIL_OK ? HIL_ERR_AUTH : r);
    return 0;
}

/* A candidate that proved the key takes the peer slot if it is free or its peer has had no
 * accepted command for a second; otherwise it is closed. */
static int admit(plant_t *p, conn_t *c, int64_t now)
{
    conn_t *peer = peer_of(p);
    if (peer && now - peer->last_accept_ns < IDLE_REPLACE_NS) {
        conn_close(p, c, NULL);
        if (pow2(++p->stats.refused))
            say("refused a client that proved the key: the peer is active (%llu refused)",
                (unsigned long long)p->stats.refused);
        return 0;
    }
    if (peer)
        conn_close(p, peer, "replaced: no accepted command for 1 s");
    c->role = PEER;
    c->last_accept_ns = now;
    c->hello_sent = 0;
    p->stats.admitted++;
    say("admitted a client to the peer slot");
    return 1;
}

/* --- commands -------------------------------------------------------------------------- */

static int echo_is_mine(const plant_t *p, const hil_command_t *c)
{
    const int slot = (int)(c->echo_seq % RING);
    return c->echo_seq != 0 && p->ring[slot].seq == c->echo_seq
           && p->ring[slot].stamp_ns == c->echo_stamp_ns;
}

/* The plant's rules for a decoded COMMAND, in their order. */
static void take_command(plant_t *p, conn_t *from, const hil_command_t *c, int64_t read_wall,
                         int64_t now)
{
    int claim = 0;
    id_entry_t *last;
    p->stats.commands++;
    if (!broken(p, BRK_SESSION) && c->session != p->session) {
        reject(p, HIL_ERR_SESSION);
        return;
    }
    if (!broken(p, BRK_FORGED_ECHO) && !echo_is_mine(p, c)) {
        reject(p, R_STALE);
        return;
    }
    if (!broken(p, BRK_STALE_ECHO)
        && (double)(read_wall - c->echo_stamp_ns) > p->opt.echo_max_age_s * 1e9) {
        reject(p, R_STALE);
        return;
    }
    if (p->owner) {
        if (!broken(p, BRK_OWNER) && c->controller_id != p->owner) {
            if (!id_find(p->refused_ids, c->controller_id)) {
                id_insert(p, p->refused_ids, c->controller_id);
                say("controller_refused: controller %08lx, the plant is driven by %08lx",
                    (unsigned long)c->controller_id, (unsigned long)p->owner);
            }
            reject(p, R_NOT_OWNER);
            return;
        }
    } else {
        if (p->released && !broken(p, BRK_EARLY_CLAIM) && c->echo_seq != p->release_seq
            && !hil_seq_newer(c->echo_seq, p->release_seq)) {
            reject(p, R_EARLY_CLAIM);  /* computed before it could see the closed valve */
            return;
        }
        claim = 1;
    }
    /* P-22: a command not seen before gives its round trip, accepted or overtaken */
    if (p->seen[c->seq % RING].seq != c->seq || p->seen[c->seq % RING].id != c->controller_id) {
        p->seen[c->seq % RING].seq = c->seq;
        p->seen[c->seq % RING].id = c->controller_id;
        p->stats.rtt_n++;
        p->stats.rtt_sum_s += (double)(read_wall - c->echo_stamp_ns) / 1e9;
    }
    last = id_find(p->last_seq, c->controller_id);
    if (!broken(p, BRK_SEQ) && last && !hil_seq_newer(c->seq, last->seq)) {
        reject(p, R_OUT_OF_ORDER);
        return;
    }
    /* accepted */
    id_insert(p, p->last_seq, c->controller_id)->seq = c->seq;
    p->stats.accepted++;
    if (claim) {
        p->owner = c->controller_id;
        p->stats.owners++;
        say("owner: controller %08lx drives the plant", (unsigned long)p->owner);
    }
    p->have_newest = 1;
    p->newest_u = c->u;
    p->newest_seq = c->seq;
    p->last_accept_ns = now;
    if (from)
        from->last_accept_ns = now;
}

/* One frame from the peer (or from a candidate that has just been admitted). */
static void take_peer_frame(plant_t *p, conn_t *c, const uint8_t *d, size_t n,
                            int64_t read_wall, int64_t now)
{
    hil_decode_opts_t o = decode_opts(p);
    hil_frame_t fr;
    int r = hil_decode(d, n, &o, &fr);
    if (r == HIL_ERR_VERSION) {
        reject(p, r);
        if (!p->version_logged[fr.peer_version]) {
            p->version_logged[fr.peer_version] = 1;
            say("peer speaks protocol v%u, this plant v%d", (unsigned)fr.peer_version,
                HIL_VERSION);
        }
        send_hello(p, c);  /* so that the peer can report the mismatch in its own terms */
        conn_close(p, c, "protocol version mismatch");
        return;
    }
    if (r != HIL_OK) {
        reject(p, r);
        return;
    }
    switch (fr.type) {
    case HIL_TYPE_HELLO:  /* the answer names our session; never to another plant */
        if (fr.f.hello.role == HIL_ROLE_CONTROLLER)
            send_hello(p, c);
        break;
    case HIL_TYPE_COMMAND: take_command(p, c, &fr.f.command, read_wall, now); break;
    default: reject(p, R_UNEXPECTED_TYPE); break;
    }
}

static void take_frame(plant_t *p, conn_t *c, const uint8_t *d, size_t n, int64_t read_wall,
                       int64_t now)
{
    if (c->role == CANDIDATE) {
        if (!proves(p, d, n) || !admit(p, c, now))
            return;
    }
    take_peer_frame(p, c, d, n, read_wall, now);
}

/* Cut frames out of the byte stream by their prefix; skip garbage to the next "HL". */
static void cut_frames(plant_t *p, conn_t *c, int64_t read_wall, int64_t now)
{
    size_t pos = 0;
    while (c->fd >= 0 && c->in_len - pos >= HIL_PREFIX_SIZE) {
        int len = hil_frame_length(c->in + pos, c->in_len - pos);
        if (len < 0) {
            const uint8_t *next;
            if (!c->in_garbage) {
                c->in_garbage = 1;
                reject(p, R_GARBAGE);  /* once per run */
            }
            if (broken(p, BRK_FRAMING)) {
                conn_close(p, c, "garbage");
                return;
            }
            next = memchr(c->in + pos + 1, HIL_MAGIC_0, c->in_len - pos - 1);
            while (next && (size_t)(next - c->in) + 1 < c->in_len && next[1] != HIL_MAGIC_1)
                next = memchr(next + 1, HIL_MAGIC_0, c->in_len - (size_t)(next + 1 - c->in));
            /* no "HL": skip it all but a trailing 'H', which the next read may complete */
            pos = next ? (size_t)(next - c->in) : c->in_len;
            continue;
        }
        if (c->in_len - pos < (size_t)len)
            break;
        c->in_garbage = 0;
        take_frame(p, c, c->in + pos, (size_t)len, read_wall, now);
        pos += (size_t)len;
    }
    if (c->fd >= 0) {
        memmove(c->in, c->in + pos, c->in_len - pos);
        c->in_len -= pos;
    }
}

static void read_conn(plant_t *p, conn_t *c, int64_t now)
{
    int k;
    for (k = 0; k < READS_PER_TICK && c->fd >= 0; k++) {
        size_t space = IN_SIZE - c->in_len;
        ssize_t r = recv(c->fd, c->in + c->in_len, space, 0);
        if (r > 0) {
            c->in_len += (size_t)r;
            cut_frames(p, c, wall_ns(), now);  /* stamped when read: the RTT's end */
            if ((size_t)r < space)
                break;
        } else if (r == 0) {
            conn_close(p, c, "closed by the other end");
        } else if (errno == EINTR) {
            continue;
        } else {
            if (errno != EAGAIN && errno != EWOULDBLOCK)
                conn_close(p, c, strerror(errno));
            break;
        }
    }
}

/* --- listening and connecting ----------------------------------------------------------- */

static int parse_endpoint(const char *ep, struct sockaddr_storage *out, socklen_t *len,
                          int passive)
{
    char host[256];
    const char *colon = strrchr(ep, ':'), *h = ep;
    size_t hl;
    struct addrinfo hints, *res;
    int rc;
    if (strncmp(ep, "tcp/", 4) == 0)
        h = ep + 4;
    if (!colon || colon <= h)
        return -1;
    hl = (size_t)(colon - h);
    if (h[0] == '[' && hl >= 2 && h[hl - 1] == ']') {
        h++;
        hl -= 2;
    }
    if (hl == 0 || hl >= sizeof host)
        return -1;
    memcpy(host, h, hl);
    host[hl] = '\0';
    memset(&hints, 0, sizeof hints);
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_STREAM;
    hints.ai_flags = passive ? AI_PASSIVE : 0;
    if ((rc = getaddrinfo(host, colon + 1, &hints, &res)) != 0) {
        say("cannot resolve %s: %s", ep, gai_strerror(rc));
        return -1;
    }
    memcpy(out, res->ai_addr, res->ai_addrlen);
    *len = res->ai_addrlen;
    freeaddrinfo(res);
    return 0;
}

static int is_loopback(const struct sockaddr_storage *a)
{
    if (a->ss_family == AF_INET) {
        const struct sockaddr_in *in = (const struct sockaddr_in *)(const void *)a;
        return (ntohl(in->sin_addr.s_addr) >> 24) == 127;
    }
    if (a->ss_family == AF_INET6) {
        static const uint8_t lo[16] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1};
        const struct sockaddr_in6 *in6 = (const struct sockaddr_in6 *)(const void *)a;
        return memcmp(&in6->sin6_addr, lo, 16) == 0;
    }
    return 0;
}

static int open_listener(plant_t *p)
{
    int one = 1, fd = socket(p->addr.ss_family, SOCK_STREAM, 0);
    if (fd < 0)
        return -1;
    setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    if (bind(fd, (struct sockaddr *)&p->addr, p->addr_len) < 0 || listen(fd, 8) < 0
        || fcntl(fd, F_SETFL, fcntl(fd, F_GETFL, 0) | O_NONBLOCK) < 0) {
        say("cannot listen on %s: %s", p->opt.listen, strerror(errno));
        close(fd);
        return -1;
    }
    p->listener = fd;
    return 0;
}

/* HOST:PORT the listener is bound to (the real port when asked for port 0). */
static void bound_endpoint(const plant_t *p, char *out, size_t size)
{
    struct sockaddr_storage a;
    socklen_t len = sizeof a;
    char host[128], port[16];
    if (getsockname(p->listener, (struct sockaddr *)&a, &len) != 0
        || getnameinfo((struct sockaddr *)&a, len, host, sizeof host, port, sizeof port,
                       NI_NUMERICHOST | NI_NUMERICSERV) != 0) {
        snprintf(out, size, "%s", p->opt.listen);
        return;
    }
    snprintf(out, size, a.ss_family == AF_INET6 ? "[%s]:%s" : "%s:%s", host, port);
}

static conn_t *free_conn(plant_t *p)
{
    int i;
    for (i = 0; i < N_CONNS; i++)
        if (p->conns[i].fd < 0)
            return &p->conns[i];
    return NULL;
}

static void accept_clients(plant_t *p, int64_t now)
{
    int k;
    for (k = 0; k < ACCEPTS_PER_TICK; k++) {
        conn_t *c;
        int fd = accept(p->listener, NULL, NULL);
        if (fd < 0)
            return;  /* EAGAIN, or e.g. EMFILE: keep serving the peer */
        if (tune(fd) < 0) {
            close(fd);
            continue;
        }
        if (broken(p, BRK_ADMISSION)) {  /* first come, first served, never replaced */
            if (peer_of(p)) {
                close(fd);
                p->stats.refused++;
                continue;
            }
            c = free_conn(p);
            if (c == NULL) {
                close(fd);
                continue;
            }
            memset(c, 0, sizeof *c);
            c->fd = fd;
            c->role = PEER;
            c->since_ns = c->last_accept_ns = now;
            p->stats.admitted++;
            continue;
        }
        {
            int i, n = 0;
            conn_t *oldest = NULL;
            for (i = 0; i < N_CONNS; i++) {
                conn_t *o = &p->conns[i];
                if (o->fd >= 0 && o->role == CANDIDATE) {
                    n++;
                    if (!oldest || o->since_ns < oldest->since_ns)
                        oldest = o;
                }
            }
            if (n >= MAX_CANDIDATES)
                conn_close(p, oldest, "evicted by a newer candidate");
        }
        c = free_conn(p);
        if (c == NULL) {  /* cannot happen: the oldest candidate made room */
            close(fd);
            continue;
        }
        memset(c, 0, sizeof *c);
        c->fd = fd;
        c->role = CANDIDATE;
        c->since_ns = now;
    }
}

static void start_connect(plant_t *p, int64_t now)
{
    int fd = socket(p->addr.ss_family, SOCK_STREAM, 0);
    if (fd < 0 || tune(fd) < 0) {
        if (fd >= 0)
            close(fd);
        p->next_attempt_ns = now + p->backoff_ns;
        return;
    }
    if (connect(fd, (struct sockaddr *)&p->addr, p->addr_len) == 0 || errno == EINPROGRESS) {
        p->pending = fd;
        p->pending_deadline_ns = now + CONNECT_TIMEOUT_NS;
        return;
    }
    close(fd);
    p->next_attempt_ns = now + p->backoff_ns;
    p->backoff_ns = p->backoff_ns * 2 > BACKOFF_MAX_NS ? BACKOFF_MAX_NS : p->backoff_ns * 2;
}

static void finish_connect(plant_t *p, short revents, int64_t now)
{
    int err = 0;
    socklen_t len = sizeof err;
    conn_t *c;
    if (getsockopt(p->pending, SOL_SOCKET, SO_ERROR, &err, &len) < 0)
        err = errno;
    if (err == 0 && !(revents & (POLLERR | POLLHUP | POLLNVAL))) {
        c = &p->conns[0];
        memset(c, 0, sizeof *c);
        c->fd = p->pending;
        c->role = PEER;  /* we chose the server: it is our peer, nothing to prove */
        c->since_ns = c->last_accept_ns = now;
        p->pending = -1;
        p->backoff_ns = BACKOFF_MIN_NS;
        p->stats.admitted++;
        say("connected to %s", p->opt.connect);
        return;
    }
    close(p->pending);
    p->pending = -1;
    p->next_attempt_ns = now + p->backoff_ns;
    p->backoff_ns = p->backoff_ns * 2 > BACKOFF_MAX_NS ? BACKOFF_MAX_NS : p->backoff_ns * 2;
}

/* Every socket, polled once per tick without waiting. */
static void service(plant_t *p, int64_t now)
{
    struct pollfd fds[N_CONNS + 2];
    conn_t *who[N_CONNS + 2];
    int n = 0, i;
    if (p->opt.connect) {
        int was_connected = p->conns[0].fd >= 0;
        if (!was_connected && p->pending < 0 && now >= p->next_attempt_ns)
            start_connect(p, now);
        if (p->pending >= 0 && now >= p->pending_deadline_ns) {
            close(p->pending);
            p->pending = -1;
            p->next_attempt_ns = now + p->backoff_ns;
            p->backoff_ns = p->backoff_ns * 2 > BACKOFF_MAX_NS ? BACKOFF_MAX_NS : p->backoff_ns * 2;
        }
        if (p->pending >= 0) {
            fds[n].fd = p->pending;
            fds[n].events = POLLOUT;
            who[n++] = NULL;
        }
    } else {
        for (i = 0; i < N_CONNS; i++) {  /* candidates that proved nothing in time */
            conn_t *c = &p->conns[i];
            if (c->fd >= 0 && c->role == CANDIDATE && now - c->since_ns > CANDIDATE_NS)
                conn_close(p, c, "proved nothing within 2 s");
        }
        fds[n].fd = p->listener;
        fds[n].events = POLLIN;
        who[n++] = NULL;
    }
    for (i = 0; i < N_CONNS; i++) {
        if (p->conns[i].fd >= 0) {
            fds[n].fd = p->conns[i].fd;
            fds[n].events = POLLIN;
            who[n++] = &p->conns[i];
        }
    }
    if (poll(fds, (nfds_t)n, 0) <= 0)
        return;
    for (i = 0; i < n; i++) {
        if (!fds[i].revents)
            continue;
        if (who[i] == NULL && fds[i].fd == p->listener)
            accept_clients(p, now);
        else if (who[i] == NULL)
            finish_connect(p, fds[i].revents, now);
        else if (who[i]->fd == fds[i].fd)  /* not closed meanwhile */
            read_conn(p, who[i], now);
    }
    if (p->opt.connect && p->conns[0].fd < 0 && p->pending < 0
        && p->next_attempt_ns < now)  /* lost: retry after the backoff */
        p->next_attempt_ns = now + p->backoff_ns;
}

/* --- one tick ----------------------------------------------------------------------------- */

static void send_state(plant_t *p, int64_t stamp_ns)
{
    hil_state_t s;
    uint8_t out[HIL_STATE_SIZE];
    conn_t *peer = peer_of(p);
    memset(&s, 0, sizeof s);
    p->state_seq = hil_next_seq(p->state_seq);
    s.seq = p->state_seq;
    s.session = p->session;
    s.stamp_ns = stamp_ns;
    s.position_m = p->x;
    s.status = p->tripped ? HIL_STATUS_WATCHDOG : 0u;
    if (p->x <= X_MIN)
        s.status |= HIL_STATUS_END_STOP_LOW;
    if (p->x >= X_MAX)
        s.status |= HIL_STATUS_END_STOP_HIGH;
    s.applied_seq = p->applied_seq;
    s.owner = p->owner;
    s.velocity_m_s = s.load_pressure_pa = s.spool = NAN;  /* not measured: channel bits clear */
    s.valve_applied = p->u;
    s.channels = HIL_CHANNEL_VALVE;
    if (!(p->u >= -1.0 && p->u <= 1.0)) {  /* only with --break value: not representable */
        s.channels = 0;
        s.valve_applied = NAN;
    }
    if (peer == NULL)
        return;
    if (!peer->hello_sent)
        send_hello(p, peer);  /* a new peer hears our HELLO before its first STATE */
    if (hil_encode_state(&s, key_of(p), p->opt.key_len, out) == HIL_OK
        && conn_send(p, peer, out, sizeof out) == 0) {
        p->ring[s.seq % RING].seq = s.seq;  /* an echo must name a STATE that went out */
        p->ring[s.seq % RING].stamp_ns = s.stamp_ns;
    }
}

static void integrate(plant_t *p, int64_t dt_ns)
{
    double x = p->x + GAIN_M_S * p->u * (double)dt_ns / 1e9;
    if (!(x >= X_MIN))  /* NaN too (only with --break value) */
        x = X_MIN;
    if (x > X_MAX)
        x = X_MAX;
    p->x = x;
}

static void tick(plant_t *p, int64_t now, int64_t now_wall, int64_t dt_ns)
{
    const int64_t watchdog_ns = (int64_t)(p->opt.watchdog_s * 1e9);
    const int64_t lapse_ns = (int64_t)(p->opt.owner_lapse_s * 1e9);
    p->have_newest = 0;
    service(p, now);
    if (p->have_newest) {  /* zero-order hold of the newest accepted command */
        p->u = p->newest_u;
        p->applied_seq = p->newest_seq;
        if (p->tripped) {
            p->tripped = 0;
            say("watchdog_clear: commands resumed (seq %lu)", (unsigned long)p->newest_seq);
        }
    }
    if (!broken(p, BRK_WATCHDOG) && now - p->last_accept_ns > watchdog_ns) {
        if (!p->tripped) {
            p->tripped = 1;
            p->stats.watchdog_trips++;
            say("watchdog_trip: no accepted command for %.1f ms",
                (double)(now - p->last_accept_ns) / 1e6);
        }
        p->u = 0.0;  /* the valve's safe state; the owner is kept */
    }
    if (p->owner && now - p->last_accept_ns > lapse_ns && !broken(p, BRK_LAPSE)) {
        say("owner_released: controller %08lx lapsed", (unsigned long)p->owner);
        p->owner = 0;
        p->released = 1;
        p->release_seq = hil_next_seq(p->state_seq);  /* this tick's STATE shows it free */
    }
    send_state(p, now_wall);
    integrate(p, dt_ns);
    if (broken(p, BRK_APPLY))
        p->u = 0.0;  /* no zero-order hold: a command moves the valve for its own tick only */
}

/* --- start-up and the loop --------------------------------------------------------------- */

static int parse_hex_key(const char *text, uint8_t *key, size_t *len)
{
    size_t n = 0;
    while (*text) {
        unsigned v;
        if (*text == ' ' || *text == '\n' || *text == '\r' || *text == '\t') {
            text++;
            continue;
        }
        if (n >= 256 || sscanf(text, "%2x", &v) != 1 || !text[1] || text[1] == '\n')
            return -1;
        key[n++] = (uint8_t)v;
        text += 2;
    }
    *len = n;
    return n >= HIL_KEY_MIN_BYTES ? 0 : -1;
}

static int read_key_file(const char *path, uint8_t *key, size_t *len)
{
    char text[1024];
    size_t n;
    FILE *f = fopen(path, "r");
    if (!f)
        return -1;
    n = fread(text, 1, sizeof text - 1, f);
    fclose(f);
    text[n] = '\0';
    return parse_hex_key(text, key, len);
}

static void usage(void)
{
    int i;
    fprintf(stderr,
            "usage: example_plant [--listen HOST:PORT | --connect HOST:PORT]\n"
            "         [--key-hex HEX | --key-file FILE] (else env HIL_KEY / HIL_KEY_FILE)\n"
            "         [--duration S] [--watchdog S] [--owner-lapse S] [--echo-max-age S]\n"
            "         [--rt-priority N] [--cpu N] [--spin-us US] [--stats-json FILE]\n"
            "         [--break RULE]...\n"
            "  RULE:");
    for (i = 0; i < N_BREAKS; i++)
        fprintf(stderr, " %s", break_names[i]);
    fputc('\n', stderr);
}

static int parse_args(int argc, char **argv, options_t *o)
{
    int i;
    const char *key_hex = NULL, *key_file = NULL;
    memset(o, 0, sizeof *o);
    o->watchdog_s = 0.196;
    o->owner_lapse_s = 0.98;
    o->echo_max_age_s = 0.555;
    o->cpu = -1;
    for (i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        char *end = NULL;
        if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) {
            usage();
            exit(0);
        }
        if (v == NULL) {
            say("%s needs a value", a);
            return -1;
        }
        i++;
        if (strcmp(a, "--listen") == 0) o->listen = v;
        else if (strcmp(a, "--connect") == 0) o->connect = v;
        else if (strcmp(a, "--key-hex") == 0) key_hex = v;
        else if (strcmp(a, "--key-file") == 0) key_file = v;
        else if (strcmp(a, "--stats-json") == 0) o->stats_json = v;
        else if (strcmp(a, "--duration") == 0) o->duration_s = strtod(v, &end);
        else if (strcmp(a, "--watchdog") == 0) o->watchdog_s = strtod(v, &end);
        else if (strcmp(a, "--owner-lapse") == 0) o->owner_lapse_s = strtod(v, &end);
        else if (strcmp(a, "--echo-max-age") == 0) o->echo_max_age_s = strtod(v, &end);
        else if (strcmp(a, "--rt-priority") == 0) o->rt_priority = (int)strtol(v, &end, 10);
        else if (strcmp(a, "--cpu") == 0) o->cpu = (int)strtol(v, &end, 10);
        else if (strcmp(a, "--spin-us") == 0) o->spin_us = strtod(v, &end);
        else if (strcmp(a, "--break") == 0) {
            int b;
            for (b = 0; b < N_BREAKS && strcmp(v, break_names[b]) != 0; b++)
                ;
            if (b == N_BREAKS) {
                say("unknown --break rule %s", v);
                return -1;
            }
            o->breaks |= 1u << b;
        } else {
            say("unknown option %s", a);
            return -1;
        }
        if (end && (*end || end == v)) {
            say("%s: not a number: %s", a, v);
            return -1;
        }
    }
    if (o->listen && o->connect) {
        say("give --listen or --connect, not both");
        return -1;
    }
    if (!o->listen && !o->connect)
        o->listen = "127.0.0.1:7600";
    if (o->spin_us < 0 || o->spin_us >= 500) {
        say("--spin-us must be in [0, 500)");
        return -1;
    }
    if (o->duration_s < 0 || o->watchdog_s <= 0 || o->owner_lapse_s <= 0
        || o->echo_max_age_s <= 0) {
        say("durations must be > 0 (--duration >= 0)");
        return -1;
    }
    if (!key_hex && !key_file) {
        key_hex = getenv("HIL_KEY");
        key_file = getenv("HIL_KEY_FILE");
        if (key_hex && !*key_hex)
            key_hex = NULL;
        if (key_file && !*key_file)
            key_file = NULL;
    }
    if (key_hex && key_file) {
        say("give a key or a key file, not both");
        return -1;
    }
    if ((key_hex && parse_hex_key(key_hex, o->key, &o->key_len) != 0)
        || (key_file && read_key_file(key_file, o->key, &o->key_len) != 0)) {
        say("the key must be hex, at least %d bytes", HIL_KEY_MIN_BYTES);
        return -1;
    }
    return 0;
}

static void realtime(const options_t *o)
{
#if defined(__linux__) && !defined(HIL_POSIX_ONLY)
    prctl(PR_SET_TIMERSLACK, 1UL, 0UL, 0UL, 0UL);  /* wake at the deadline, not 50 us later */
    {   /* no deep idle state between ticks while we run (PM QoS; held until exit) */
        int fd = open("/dev/cpu_dma_latency", O_WRONLY);
        int32_t zero = 0;
        if (fd < 0 || write(fd, &zero, sizeof zero) != (ssize_t)sizeof zero)
            say("no zero wake-up latency request (/dev/cpu_dma_latency): wake-ups may be late");
    }
#endif
    if (o->rt_priority > 0) {
        struct sched_param sp;
        memset(&sp, 0, sizeof sp);
        sp.sched_priority = o->rt_priority;
        if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0)
            say("SCHED_FIFO %d not permitted (%s): running with the default scheduler",
                o->rt_priority, strerror(errno));
        else
            say("SCHED_FIFO priority %d", o->rt_priority);
        if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0)
            say("mlockall failed (%s): pages may fault in the loop", strerror(errno));
    }
    if (o->cpu >= 0) {
#if defined(__linux__) && !defined(HIL_POSIX_ONLY)
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(o->cpu, &set);
        if (sched_setaffinity(0, sizeof set, &set) != 0)
            say("cannot pin to CPU %d (%s): running unpinned", o->cpu, strerror(errno));
        else
            say("pinned to CPU %d", o->cpu);
#else
        say("--cpu is not supported on this platform: running unpinned");
#endif
    }
}

static void json_stats(const plant_t *p, char *buf, size_t size)
{
    const stats_t *s = &p->stats;
    size_t n = 0;
    int r, first = 1;
    char rtt[32];
#define PUT(...) (n += (size_t)snprintf(buf + n, n < size ? size - n : 0, __VA_ARGS__))
    if (s->rtt_n)
        snprintf(rtt, sizeof rtt, "%.9g", s->rtt_sum_s / (double)s->rtt_n);
    else
        snprintf(rtt, sizeof rtt, "null");
    PUT("{\"node\": \"c-plant\", \"final\": {\"ticks\": %llu, \"overruns\": %llu, "
        "\"skipped\": %llu, ", (unsigned long long)s->ticks, (unsigned long long)s->overruns,
        (unsigned long long)s->skipped);
    if (s->lateness.count)
        PUT("\"lateness_us\": {\"p50\": %.1f, \"p99\": %.1f, \"p99.9\": %.1f, \"max\": %.1f}, ",
            hist_percentile_us(&s->lateness, 50), hist_percentile_us(&s->lateness, 99),
            hist_percentile_us(&s->lateness, 99.9), hist_percentile_us(&s->lateness, 100));
    else
        PUT("\"lateness_us\": {\"p50\": null, \"p99\": null, \"p99.9\": null, \"max\": null}, ");
    /* lateness_us is from the deadline a late tick skipped to (hil.core.rt.Ticker's); this is
     * from the one it missed */
    PUT("\"worst_late_us\": %.1f, ", (double)s->worst_late_ns / 1e3);
    PUT("\"commands\": %llu, \"accepted\": %llu, \"rejected\": {",
        (unsigned long long)s->commands, (unsigned long long)s->accepted);
    for (r = 1; r < R_COUNT; r++) {
        if (!s->rejected[r])
            continue;
        PUT("%s\"%s\": %llu", first ? "" : ", ", reason_name(r),
            (unsigned long long)s->rejected[r]);
        first = 0;
    }
    PUT("}, \"rtt_n\": %llu, \"rtt_mean_s\": %s, \"watchdog_trips\": %llu, \"owners\": %llu, "
        "\"admitted\": %llu, \"refused\": %llu, \"hellos\": %llu, \"dropped\": %llu, "
        "\"session\": %lu, \"period_ns\": %lld, \"breaks\": [",
        (unsigned long long)s->rtt_n, rtt, (unsigned long long)s->watchdog_trips,
        (unsigned long long)s->owners, (unsigned long long)s->admitted,
        (unsigned long long)s->refused, (unsigned long long)s->hellos,
        (unsigned long long)s->dropped, (unsigned long)p->session, (long long)p->period_ns);
    first = 1;
    for (r = 0; r < N_BREAKS; r++) {
        if (p->opt.breaks & (1u << r)) {
            PUT("%s\"%s\"", first ? "" : ", ", break_names[r]);
            first = 0;
        }
    }
    PUT("]}}");
#undef PUT
}

int main(int argc, char **argv)
{
    plant_t *p = &g_plant;
    struct sigaction sa;
    int64_t start, deadline, end = 0;
    int i;
    char json[4096], endpoint[300];
    uint64_t seed;

    if (parse_args(argc, argv, &p->opt) != 0) {
        usage();
        return 2;
    }
    if (parse_endpoint(p->opt.listen ? p->opt.listen : p->opt.connect, &p->addr, &p->addr_len,
                       p->opt.listen != NULL) != 0) {
        say("bad endpoint %s (HOST:PORT)", p->opt.listen ? p->opt.listen : p->opt.connect);
        return 2;
    }
    if (!p->opt.key_len && !is_loopback(&p->addr)
        && !(getenv("HIL_INSECURE") && strcmp(getenv("HIL_INSECURE"), "1") == 0)) {
        say("%s is reachable beyond this machine and no session key is set: set HIL_KEY "
            "(the same on both nodes), or HIL_INSECURE=1 to run unauthenticated anyway",
            p->opt.listen ? p->opt.listen : p->opt.connect);
        return 2;
    }
    if (urandom(&p->session, sizeof p->session) != 0 || urandom(&seed, sizeof seed) != 0) {
        say("cannot read /dev/urandom");
        return 1;
    }
    while (p->session == 0 && urandom(&p->session, sizeof p->session) == 0)
        ;
    p->rng = seed;
    for (i = 0; i < N_CONNS; i++)
        p->conns[i].fd = -1;
    p->listener = p->pending = -1;
    p->backoff_ns = BACKOFF_MIN_NS;
    p->x = X_START;
    p->tripped = !broken(p, BRK_WATCHDOG);  /* no controller yet: the valve starts closed */
    p->period_ns = broken(p, BRK_PERIOD) ? 2 * PERIOD_NS : PERIOD_NS;

    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    sa.sa_handler = SIG_IGN;
    sigaction(SIGPIPE, &sa, NULL);

    if (p->opt.listen && open_listener(p) != 0)
        return 1;
    realtime(&p->opt);
    if (p->opt.listen)
        bound_endpoint(p, endpoint, sizeof endpoint);
    say("session %08lx, %s %s, %s, tick %lld us", (unsigned long)p->session,
        p->opt.listen ? "listening on" : "connecting to",
        p->opt.listen ? endpoint : p->opt.connect,
        p->opt.key_len ? "frames signed and verified with the session key"
                       : "no session key, frames are not authenticated",
        (long long)(p->period_ns / 1000));
    for (i = 0; i < N_BREAKS; i++)
        if (p->opt.breaks & (1u << i))
            say("BROKEN ON PURPOSE: --break %s", break_names[i]);

    start = mono_ns();
    p->last_accept_ns = start;
    if (p->opt.duration_s > 0)
        end = start + (int64_t)(p->opt.duration_s * 1e9);
    deadline = start;
    while (!g_stop && (end == 0 || mono_ns() < end)) {
        struct timespec ts;
        int64_t woke, skipped = 0, done;
        deadline += p->period_ns;
        ts.tv_sec = (time_t)(deadline / NS);
        ts.tv_nsec = (long)(deadline % NS);
        if (p->opt.spin_us > 0) {  /* sleep to spin_us before the deadline, then spin */
            int64_t wake = deadline - (int64_t)(p->opt.spin_us * 1e3);
            ts.tv_sec = (time_t)(wake / NS);
            ts.tv_nsec = (long)(wake % NS);
        }
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR && !g_stop)
            ;
        if (g_stop)
            break;
        while (p->opt.spin_us > 0 && mono_ns() < deadline)
            ;
        woke = mono_ns();
        if (woke - deadline > p->stats.worst_late_ns)
            p->stats.worst_late_ns = woke - deadline;
        if (woke >= deadline + p->period_ns) {  /* missed whole periods: stay on the grid */
            skipped = (woke - deadline) / p->period_ns;
            deadline += skipped * p->period_ns;
        }
        hist_add(&p->stats.lateness, woke - deadline);
        tick(p, woke, wall_ns(), (1 + skipped) * p->period_ns);
        done = mono_ns();
        p->stats.ticks += 1 + (uint64_t)skipped;
        p->stats.skipped += (uint64_t)skipped;
        if (skipped || done > deadline + p->period_ns) {
            if (pow2(++p->stats.overruns))
                say("overrun: %lld us late, %lld skipped (%llu overruns)",
                    (long long)((woke - deadline) / 1000), (long long)skipped,
                    (unsigned long long)p->stats.overruns);
        }
    }
    p->u = 0.0;  /* safe state on the way out */
    for (i = 0; i < N_CONNS; i++)
        conn_close(p, &p->conns[i], NULL);
    if (p->listener >= 0)
        close(p->listener);
    if (p->pending >= 0)
        close(p->pending);
    json_stats(p, json, sizeof json);
    if (p->opt.stats_json) {
        FILE *f = fopen(p->opt.stats_json, "w");
        if (!f || fputs(json, f) < 0 || fclose(f) != 0)
            say("cannot write %s", p->opt.stats_json);
    }
    printf("%s\n", json);
    return 0;
}
