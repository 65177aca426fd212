/* board_native: the firmware's link layer, piece queue, safety, piece evaluation and
 * generated control step as a host program that talks over a pseudo-terminal.
 *
 *   board_native --pty [--fast | --step] [--record FILE] [--plant ideal|hold]
 *                [--pose C,C,...] [--boot-id N] [--max-ticks N]
 *
 * The generic runtime sources (isr.c's rt_tick, safety.c, queue.c) and the link layer
 * run on the native port of the board interface (board.h, native/board_port.h). One
 * thread: the main loop moves bytes between the pty and the UART rings, calls
 * rt_link_poll(), and runs rt_tick() from a virtual clock:
 *   default  in real time at the model's rate (Timer1's exact period; ppoll for bytes
 *            until the deadline, clock_nanosleep to it);
 *   --fast   free-running: one tick whenever a pass of the loop read nothing.
 *   --step   ticks on the host's word (stdin, a pipe): the line "t N [B]" runs N ticks,
 *            the link polled before each, and is answered "t TICK" on stdout once they
 *            ran; with B (the bytes the host has written to the pty so far) the ticks
 *            wait until the board has read that many (or its receive ring is full), so
 *            a frame written before the command is taken before the ticks, whatever the
 *            kernel's pty latency;
 *            "b MASK" blocks the joints of the bit mask (their measured count stays
 *            where it is, a joint held by an obstacle; "b 0" frees them), answered
 *            "b MASK". Between commands the link is served and no tick runs, so a host
 *            that waits for its frames' answers before it asks for ticks gets the same
 *            run every time.
 * The link layer's clock (heartbeats, host silence) is the wall clock in the first two
 * modes; with --step it is the tick count, as on the AVR.
 *
 * Sensors (--plant): "ideal" feeds back q_meas = the previous tick's setpoint rounded
 * to whole counts (a perfect actuator one tick behind); "hold" keeps every joint at
 * --pose (counts, default 0), which is also the ideal plant's pose at boot.
 *
 * Output: the first line on stdout is JSON: {"pty": slave path, "pid", "boot_id",
 * "rate_mhz", "n_joints", "queue_depth", "model_hash", "fast", "plant"}.
 * --record FILE: one little-endian record per tick: u32 tick, u8 state, u8 fault,
 * u8 mode (the control step's: 0 LIMP, 1 HOLD, 2 TRACK), u8 queue_used (committed
 * slots after the tick), then per joint i32 q_des[n] (counts Q8, the tick's setpoint),
 * q_meas[n] (counts, read at the tick's start), qd_des[n] (the control step's desired
 * velocity, after the clamp), hold_q8[n] (the held pose after the tick, counts Q8),
 * torque[n] (commanded, torque Q, after the cuts) and duty[n].
 * Exit 0 on SIGTERM/SIGINT, on end of file of stdin when stdin is a pipe or socket (the
 * parent went away), or after --max-ticks; 2 on a usage or system error. */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "armloop_native.h"
#include "hal.h"
#include "linklayer.h"
#include "queue.h"
#include "runtime.h"
#include "safety.h"
#include "uart.h"

#define N ARMLOOP_N_JOINTS

static volatile sig_atomic_t quit;
static uint64_t t0_ns;
static uint64_t period_ns;
static uint32_t boot_id;
static FILE *record;
static int plant_hold;
static int step_mode;
static uint32_t blocked; /* --step "b MASK": joints whose measured count stays put */
static unsigned long long rx_total; /* bytes read from the pty */
static int32_t pose[N];
static const uint8_t sensor_pot[N] = NATIVE_SENSOR_POT;
static const uint8_t sensor_index[N] = NATIVE_SENSOR_INDEX;
static const int encoder_bits[N] = ARMLOOP_ENCODER_BITS;

static void die(const char *what)
{
    fprintf(stderr, "board_native: %s: %s\n", what, strerror(errno));
    exit(2);
}

static void usage(const char *msg)
{
    fprintf(stderr, "board_native: %s\nusage: board_native --pty [--fast | --step] "
                    "[--record FILE] [--plant ideal|hold] [--pose C,C,...] [--boot-id N] "
                    "[--max-ticks N]\n",
            msg);
    exit(2);
}

static uint64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static struct timespec ts_of(uint64_t ns)
{
    struct timespec ts;
    ts.tv_sec = (time_t)(ns / 1000000000ull);
    ts.tv_nsec = (long)(ns % 1000000000ull);
    return ts;
}

/* ---- link layer hooks ---- */

uint32_t link_platform_clock(void)
{
    if (step_mode) {
        return rt_tick_count;
    }
    return (uint32_t)((mono_ns() - t0_ns) / period_ns);
}

uint32_t link_platform_boot_id(void)
{
    return boot_id;
}

/* ---- plant ---- */

static void write_sensors(const int32_t *counts)
{
    uint8_t j;
    for (j = 0; j < N; j++) {
        if (sensor_pot[j]) {
#if RT_N_POT > 0
            int shift = encoder_bits[j] - 10;
            int32_t raw = shift >= 0 ? counts[j] / (1L << shift) : counts[j] * (1L << -shift);
            raw += 512;
            hal_pot_raw[sensor_index[j]] = (uint16_t)(raw < 0 ? 0 : (raw > 1023 ? 1023 : raw));
#endif
        } else {
#if RT_N_QUAD > 0
            /* "hold": the edges since the last tick, as the AVR's pin-change decoder adds
             * them (the firmware may have set the count meanwhile: homing); "ideal"
             * follows the firmware's own setpoint, in its own counts */
            static int32_t last[N];
            if (plant_hold) {
                hal_quad_count[sensor_index[j]] += counts[j] - last[j];
            } else {
                hal_quad_count[sensor_index[j]] = counts[j];
            }
            last[j] = counts[j];
#endif
        }
    }
    (void)encoder_bits;
}

static void put_i32s(uint8_t *at, const int32_t *v)
{
    memcpy(at, v, 4 * N); /* little-endian hosts only (x86-64, aarch64) */
}

static void run_tick(void)
{
    static rt_status_t st;
    static int32_t meas[N];
    static int have_setpoint;
    uint8_t rec[8 + 4 * N * 6];
    int32_t duty[N];
    uint8_t j, mode;

    for (j = 0; j < N; j++) {
        if (plant_hold || !have_setpoint) {
            meas[j] = pose[j];
        } else if (!(blocked >> j & 1u)) {
            meas[j] = (int32_t)(((int64_t)st.setpoint_q8[j] + 128) >> 8);
        }
    }
    write_sensors(meas);
    rt_tick();
    rt_get_status(&st);
    have_setpoint = st.state != RT_STATE_LIMP;
    if (record == NULL) {
        return;
    }
    mode = st.state == RT_STATE_LIMP ? 0u
           : (st.state == RT_STATE_RUN || st.state == RT_STATE_STOPPING) ? 2u : 1u;
    memcpy(rec, &st.tick, 4); /* little-endian hosts only (x86-64, aarch64) */
    rec[4] = st.state;
    rec[5] = st.fault;
    rec[6] = mode;
    rec[7] = st.queue_used;
    for (j = 0; j < N; j++) {
        duty[j] = st.duty[j];
    }
    put_i32s(rec + 8, st.setpoint_q8);
    put_i32s(rec + 8 + 4 * N, st.q_meas);
    put_i32s(rec + 8 + 8 * N, rt_in.qd_des);
    put_i32s(rec + 8 + 12 * N, rt_s.hold_q8);
    put_i32s(rec + 8 + 16 * N, st.torque);
    put_i32s(rec + 8 + 20 * N, duty);
    if (fwrite(rec, sizeof rec, 1, record) != 1) {
        die("writing the record file");
    }
}

/* ---- pty ---- */

static int open_pty(char *path, size_t cap, int *slave)
{
    struct termios tio;
    int m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) != 0 || unlockpt(m) != 0) {
        die("posix_openpt");
    }
    if (ptsname_r(m, path, cap) != 0) {
        die("ptsname");
    }
    /* Keep one slave descriptor open in raw mode: no echo of the board's bytes back
     * into its own receiver, and no hang-up while the host closes and reopens. */
    *slave = open(path, O_RDWR | O_NOCTTY);
    if (*slave < 0 || tcgetattr(*slave, &tio) != 0) {
        die("opening the pty slave");
    }
    cfmakeraw(&tio);
    if (tcsetattr(*slave, TCSANOW, &tio) != 0) {
        die("tcsetattr");
    }
    if (fcntl(m, F_SETFL, fcntl(m, F_GETFL) | O_NONBLOCK) != 0) {
        die("fcntl");
    }
    return m;
}

/* One pass: pty -> receive ring, the link layer, transmit ring -> pty. Returns the
 * number of bytes read. */
static int io_pass(int master)
{
    uint8_t buf[UART_TX_SIZE > UART_RX_SIZE ? UART_TX_SIZE : UART_RX_SIZE];
    int got = 0;
    uint8_t room = uart_native_rx_free();
    uint8_t n;
    if (room > 0) {
        ssize_t r = read(master, buf, room);
        if (r > 0) {
            ssize_t i;
            for (i = 0; i < r; i++) {
                uart_native_rx_put(buf[i]);
            }
            got = (int)r;
            rx_total += (unsigned long long)r;
        } else if (r < 0 && errno != EAGAIN && errno != EIO && errno != EINTR) {
            die("reading the pty");
        }
    }
    rt_link_poll();
    n = uart_native_tx_peek(buf, sizeof buf);
    if (n > 0) {
        ssize_t w = write(master, buf, n);
        if (w > 0) {
            uart_native_tx_drop((uint8_t)w);
        } else if (w < 0 && errno != EAGAIN && errno != EIO && errno != EINTR) {
            die("writing the pty");
        }
    }
    return got;
}

static void on_signal(int sig)
{
    (void)sig;
    quit = 1;
}

/* --step: one command line from the host; the ticks it asks for (0: none), and in
 * *want_rx the bytes to have read before them. */
static unsigned long step_command(const char *line, unsigned long long *want_rx)
{
    char *end;
    unsigned long v;
    if ((line[0] == 't' || line[0] == 'b') && line[1] == ' ') {
        v = strtoul(line + 2, &end, 0);
        if (line[0] == 't' && end != line + 2 && *end == ' ') {
            char *end2;
            *want_rx = strtoull(end + 1, &end2, 0);
            end = end2;
        }
        if (end != line + 2 && *end == '\0') {
            if (line[0] == 't') {
                if (v == 0) {
                    printf("t %lu\n", (unsigned long)rt_tick_count);
                    fflush(stdout);
                }
                return v;
            }
            blocked = (uint32_t)v;
            printf("b %lu\n", v);
            fflush(stdout);
            return 0;
        }
    }
    fprintf(stderr, "board_native: unknown --step command '%s'\n", line);
    exit(2);
}

/* --step: the main loop. Returns when stdin ends or a signal asks. */
static void step_loop(int master, const sigset_t *unblocked)
{
    char line[64];
    size_t len = 0;
    unsigned long pending = 0;
    unsigned long long want_rx = 0;
    while (!quit) {
        struct pollfd fds[2];
        struct timespec timeout = ts_of(50000000ull);
        int got = io_pass(master);
        if (pending > 0 && rx_total < want_rx && uart_native_rx_free() > 0) {
            /* the host's bytes are on their way through the pty: wait for them (and
             * end with the host) */
            fds[0].fd = master;
            fds[0].events = POLLIN;
            fds[1].fd = 0;
            fds[1].events = 0;
            timeout = ts_of(1000000ull);
            if (ppoll(fds, 2, &timeout, unblocked) > 0 && (fds[1].revents & POLLHUP)) {
                return;
            }
            continue;
        }
        if (pending > 0) {
            run_tick();
            if (--pending == 0) {
                if (record != NULL) {
                    fflush(record);
                }
                printf("t %lu\n", (unsigned long)rt_tick_count);
                fflush(stdout);
            }
            continue;
        }
        if (got) {
            continue;
        }
        fds[0].fd = master;
        fds[0].events = (short)(POLLIN | (uart_tx_empty() ? 0 : POLLOUT));
        fds[1].fd = 0;
        fds[1].events = POLLIN;
        if (ppoll(fds, 2, &timeout, unblocked) > 0 && (fds[1].revents & (POLLIN | POLLHUP))) {
            char c;
            if (read(0, &c, 1) <= 0) {
                return; /* the parent went away */
            }
            if (c == '\n') {
                line[len] = '\0';
                len = 0;
                pending = step_command(line, &want_rx);
            } else if (len + 1 < sizeof line) {
                line[len++] = c;
            }
        }
    }
}

static void parse_pose(const char *s)
{
    uint8_t j;
    char *end;
    for (j = 0; j < N; j++) {
        long v = strtol(s, &end, 10);
        if (end == s) {
            usage("--pose needs one integer (counts) per joint");
        }
        pose[j] = (int32_t)v;
        if (j + 1 < N) {
            if (*end != ',') {
                usage("--pose needs one integer (counts) per joint, comma-separated");
            }
            s = end + 1;
        }
    }
    if (*end != '\0') {
        usage("--pose has more values than joints");
    }
}

int main(int argc, char **argv)
{
    char path[128];
    const char *record_path = NULL;
    int use_pty = 0, fast = 0, slave, master, watch_stdin;
    unsigned long long max_ticks = 0, ticks = 0;
    uint64_t next;
    struct stat sb;
    struct sigaction sa;
    sigset_t block, unblocked;
    int i;

    boot_id = (uint32_t)(mono_ns() ^ ((uint64_t)getpid() << 16));
    for (i = 1; i < argc; i++) {
        const char *a = argv[i];
        if (strcmp(a, "--pty") == 0) {
            use_pty = 1;
        } else if (strcmp(a, "--fast") == 0) {
            fast = 1;
        } else if (strcmp(a, "--step") == 0) {
            step_mode = 1;
        } else if (strcmp(a, "--record") == 0 && i + 1 < argc) {
            record_path = argv[++i];
        } else if (strcmp(a, "--plant") == 0 && i + 1 < argc) {
            const char *p = argv[++i];
            if (strcmp(p, "hold") == 0) {
                plant_hold = 1;
            } else if (strcmp(p, "ideal") != 0) {
                usage("--plant is ideal or hold");
            }
        } else if (strcmp(a, "--pose") == 0 && i + 1 < argc) {
            parse_pose(argv[++i]);
        } else if (strcmp(a, "--boot-id") == 0 && i + 1 < argc) {
            boot_id = (uint32_t)strtoul(argv[++i], NULL, 0);
        } else if (strcmp(a, "--max-ticks") == 0 && i + 1 < argc) {
            max_ticks = strtoull(argv[++i], NULL, 0);
        } else {
            usage(a);
        }
    }
    if (!use_pty) {
        usage("--pty is required (the only transport)");
    }
    if (step_mode && fast) {
        usage("--fast and --step exclude each other");
    }
    if (record_path != NULL && (record = fopen(record_path, "wb")) == NULL) {
        die(record_path);
    }

    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);
    sigemptyset(&block);
    sigaddset(&block, SIGTERM);
    sigaddset(&block, SIGINT);
    sigprocmask(SIG_BLOCK, &block, &unblocked); /* delivered only inside ppoll */

    master = open_pty(path, sizeof path, &slave);
    watch_stdin = fstat(0, &sb) == 0 && (S_ISFIFO(sb.st_mode) || S_ISSOCK(sb.st_mode));
    if (step_mode && !watch_stdin) {
        usage("--step takes its commands on stdin, a pipe");
    }

    period_ns = 1000000000ull * ARMLOOP_TIMER1_PRESCALER * (ARMLOOP_TIMER1_TOP + 1ull) /
                ARMLOOP_F_CPU;
    t0_ns = mono_ns();
    hal_init();
    rt_safety_init(BOARD_RESET_POWER_ON);
    rt_link_init();

    printf("{\"pty\": \"%s\", \"pid\": %ld, \"boot_id\": %lu, \"rate_mhz\": %llu, "
           "\"n_joints\": %u, \"queue_depth\": %u, \"model_hash\": \"%s\", \"fast\": %s, "
           "\"step\": %s, \"plant\": \"%s\"}\n",
           path, (long)getpid(), (unsigned long)boot_id,
           (unsigned long long)(1000000000000ull / period_ns), (unsigned)N,
           (unsigned)RT_QUEUE_DEPTH, ARMLOOP_MODEL_HASH, fast ? "true" : "false",
           step_mode ? "true" : "false", plant_hold ? "hold" : "ideal");
    fflush(stdout);
    if (step_mode) {
        step_loop(master, &unblocked);
        quit = 1;
    }

    next = t0_ns + period_ns;
    while (!quit) {
        struct pollfd fds[2];
        struct timespec timeout;
        uint64_t now;
        int got = io_pass(master), nfds = 1;

        if (fast) {
            if (!got) {
                run_tick();
                ticks++;
            }
            timeout = ts_of(0);
        } else {
            now = mono_ns();
            if (now >= next) {
                run_tick();
                ticks++;
                next += period_ns;
                if (now > next + 1000000000ull) {
                    next = now + period_ns; /* suspended for over a second: resynchronise */
                }
                continue;
            }
            if (got) {
                continue;
            }
            if (record != NULL) {
                fflush(record);
            }
            timeout = ts_of(next - now);
        }
        if (max_ticks != 0 && ticks >= max_ticks) {
            break;
        }
        fds[0].fd = master;
        fds[0].events = (short)(POLLIN | (uart_tx_empty() ? 0 : POLLOUT));
        if (watch_stdin) {
            fds[1].fd = 0;
            fds[1].events = POLLIN;
            nfds = 2;
        }
        if (fast && (ticks & 1023u) != 0 && !got) {
            continue; /* free-running: look at signals and stdin every 1024 ticks */
        }
        if (ppoll(fds, (nfds_t)nfds, &timeout, &unblocked) > 0 && watch_stdin &&
            (fds[1].revents & (POLLIN | POLLHUP))) {
            char c;
            if (read(0, &c, 1) <= 0) {
                break; /* the parent went away */
            }
        }
        if (!fast && !quit) {
            struct timespec dl = ts_of(next);
            now = mono_ns();
            if (now < next && next - now < 200000ull) {
                clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &dl, NULL);
            }
        }
    }
    if (record != NULL) {
        fclose(record);
    }
    close(master);
    close(slave);
    return 0;
}
