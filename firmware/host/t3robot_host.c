/*
 * t3robot_host: a robot built from the t3link library, on a POSIX serial port or pty.
 *
 * What a robot's firmware does, with a simulated unicycle in place of the motors and
 * encoders: feed every received byte to t3_link_feed, apply t3_link_drive once per period
 * T (clamped to the robot's own limits, then to its drive's acceleration limits, t3_drive.h),
 * integrate the unicycle, and send the next frame
 * of its stream (t3_link_next_frame: telemetry, a SEAL every 10th tick).  Its epochs are the
 * firmware's (protocol v3 section 6): t3_epoch_derive over its robot id, a boot counter in
 * an emulated EEPROM file (t3_bootcount.h, --eeprom; one boot per run), the link's sub and
 * 8 bytes of entropy from /dev/urandom (or --entropy HEX, to repeat a run); without a key,
 * random.  The
 * plant is the one of t3mpc_ros.core.plants.UnicyclePlant (firmware/plant/t3plant.h, shared
 * with t3sim, options and all), so that the closed loop of a robot-mode scenario can be
 * compared with the Python emulator and the offline loop.  As the emulator, the robot is
 * parked (not integrated) until its first driving command.
 *
 *   t3robot_host (--fd N | --port PATH) (--key-file F | --no-auth) [--robot-id ID]
 *                [--eeprom FILE] [--entropy HEX16] [--x0 X Y THETA] [--F KIND COEF I J]... [--d-constant C]
 *                [--d-sin AMPLITUDE FREQ_HZ PHASE]... [--T 0.02] [--substeps 4]
 *                [--timeout-ms 200] [--v-max 1.27] [--omega-max 3.175]
 *                [--a-max 0] [--alpha-max 0] [--hard-stop] [--duration S] [--stats FILE]
 *   t3robot_host [plant options] [drive options] --simulate STEPS V OMEGA    (last option)
 *
 * The plant options are t3plant.h's (KIND: const, linear, sin, cos, square or prod).  It runs until
 * SIGINT/SIGTERM or --duration, then writes its statistics (JSON) to --stats.  Exit 0, or
 * 2 with a one-line message on bad arguments.  --simulate integrates STEPS periods with
 * (V, OMEGA) commanded from rest (through the drive's limits), prints the pose (%.17g) and
 * the number of limited periods, and exits: a check of the plant model and the drive.
 * --a-max and --alpha-max (m/s^2, rad/s^2; 0: none) are the drive's acceleration limits;
 * stops ramp down at them unless --hard-stop (then a stop is zero at once).
 */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "t3_bootcount.h"
#include "t3link.h"
#include "t3plant.h"

static volatile sig_atomic_t stop_requested;
static FILE *urandom;

/* The firmware's epoch source: the link's key, this boot's count and entropy. */
typedef struct {
    const t3_link *link;
    uint16_t robot_id;
    uint32_t boot_count;
    uint8_t entropy[T3_ENTROPY];
} epoch_source;

static uint32_t derived_epoch(void *ctx, uint16_t sub)
{
    const epoch_source *src = (const epoch_source *)ctx;
    return t3_epoch_derive(&src->link->key, src->robot_id, src->boot_count, sub, src->entropy);
}

static uint32_t random_epoch(void *ctx, uint16_t sub)
{
    uint32_t epoch = 0;
    (void)ctx;
    (void)sub;
    while (epoch == 0)
        if (fread(&epoch, sizeof epoch, 1, urandom) != 1) return 0;
    return epoch;
}

/* The emulated EEPROM: a file of T3_BOOTCOUNT_BYTES bytes (0xFF, erased, when new). */
static uint8_t eeprom[T3_BOOTCOUNT_BYTES];

static uint8_t ee_read(void *ctx, uint16_t addr)
{
    (void)ctx;
    return eeprom[addr % T3_BOOTCOUNT_BYTES];
}

static void ee_write(void *ctx, uint16_t addr, uint8_t value)
{
    /* Byte by byte to the file, as an EEPROM is written (a kill between two bytes is a
     * reset between two byte writes). */
    FILE *f = (FILE *)ctx;
    eeprom[addr % T3_BOOTCOUNT_BYTES] = value;
    if (fseek(f, (long)(addr % T3_BOOTCOUNT_BYTES), SEEK_SET) == 0) {
        fputc(value, f);
        fflush(f);
    }
}

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

#define PROGRAM "t3robot_host"
#define die(what, value, allowed) t3plant_die(PROGRAM, what, value, allowed)
#define number_arg(what, text) t3plant_number(PROGRAM, what, text)

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int read_key(const char *path, uint8_t *key, size_t *len)
{
    /* The bridge's format (docs/protocol.md section 9): hex digits, whitespace around. */
    char text[300];
    size_t n, i, start = 0, end;
    struct stat st;
    FILE *f;
    /* A regular file, checked before it is opened (a FIFO would block the open). */
    if (stat(path, &st) != 0 || !S_ISREG(st.st_mode)) return -1;
    f = fopen(path, "r");
    if (!f) return -1;
    n = fread(text, 1, sizeof text - 1, f);
    fclose(f);
    text[n] = '\0';
    while (start < n && (text[start] == ' ' || text[start] == '\n' || text[start] == '\r' ||
                         text[start] == '\t'))
        ++start;
    end = start;
    while (end < n && strchr("0123456789abcdefABCDEF", text[end]) && text[end]) ++end;
    if ((end - start) % 2 || (end - start) / 2 < T3_KEY_MIN || (end - start) / 2 > T3_KEY_MAX)
        return -1;
    for (i = 0; i < (end - start) / 2; ++i) {
        unsigned value;
        if (sscanf(text + start + 2 * i, "%2x", &value) != 1) return -1;
        key[i] = (uint8_t)value;
    }
    *len = (end - start) / 2;
    return 0;
}

int main(int argc, char **argv)
{
    int fd = -1, auth = -1, a;
    const char *stats_path = NULL;
    uint8_t key[T3_KEY_MAX];
    size_t key_len = 0;
    double x[3], T, v_max = 1.27, omega_max = 3.175, duration = 0.0;
    double a_max = 0.0, alpha_max = 0.0;
    int hard_stop = 0;
    long robot_id = 0;
    const char *eeprom_path = NULL, *entropy_hex = NULL;
    static epoch_source source;
    t3plant plant;
    t3_drive drive;
    long timeout_ms = T3_COMMAND_TIMEOUT_MS;
    static t3_link link;
    /* Statistics beyond the library's. */
    unsigned long steps = 0, parked_periods = 0, limited = 0, telemetry_frames = 0,
                  seal_frames = 0, bytes_out = 0, tx_lost = 0, late_resyncs = 0,
                  read_errors = 0, stops = 0, watchdog_stops = 0;
    int parked = 1;
    double applied[2] = {0.0, 0.0};

    t3plant_init(&plant);
    for (a = 1; a < argc; ++a) {
        const char *opt = argv[a];
#define NEED(k) do { if (a + (k) >= argc) die(opt, "", "needs more values"); } while (0)
        if (t3plant_option(&plant, PROGRAM, argc, argv, &a)) {
            if (!strcmp(opt, "--T") && plant.T < 0.02)
                die(opt, argv[a], ">= 0.02 s (the link carries one frame per 20 ms)");
        } else if (!strcmp(opt, "--fd")) {
            NEED(1);
            fd = (int)number_arg(opt, argv[++a]);
        } else if (!strcmp(opt, "--port")) {
            struct termios tio;
            NEED(1);
            fd = open(argv[++a], O_RDWR | O_NOCTTY);
            if (fd < 0) die(opt, argv[a], strerror(errno));
            if (tcgetattr(fd, &tio) == 0) {
                /* Raw 8N1 (what cfmakeraw does, which POSIX does not define). */
                tio.c_iflag &= ~(tcflag_t)(IGNBRK | BRKINT | PARMRK | ISTRIP | INLCR | IGNCR |
                                           ICRNL | IXON);
                tio.c_oflag &= ~(tcflag_t)OPOST;
                tio.c_lflag &= ~(tcflag_t)(ECHO | ECHONL | ICANON | ISIG | IEXTEN);
                tio.c_cflag &= ~(tcflag_t)(CSIZE | PARENB);
                tio.c_cflag |= CS8;
                cfsetispeed(&tio, B9600);
                cfsetospeed(&tio, B9600);
                tcsetattr(fd, TCSANOW, &tio);
            }
        } else if (!strcmp(opt, "--key-file")) {
            NEED(1);
            if (read_key(argv[++a], key, &key_len) != 0)
                die(opt, argv[a], "a readable file holding a 16..64-byte key in hex");
            auth = 1;
        } else if (!strcmp(opt, "--no-auth")) {
            auth = 0;
        } else if (!strcmp(opt, "--robot-id")) {
            NEED(1);
            robot_id = (long)number_arg(opt, argv[++a]);
            if (robot_id < 0 || robot_id > 65535 || robot_id != atof(argv[a]))
                die(opt, argv[a], "an integer in 0..65535");
        } else if (!strcmp(opt, "--eeprom")) {
            NEED(1);
            eeprom_path = argv[++a];
        } else if (!strcmp(opt, "--entropy")) {
            unsigned k;
            NEED(1);
            entropy_hex = argv[++a];
            if (strlen(entropy_hex) != 2 * T3_ENTROPY ||
                strspn(entropy_hex, "0123456789abcdefABCDEF") != 2 * T3_ENTROPY)
                die(opt, entropy_hex, "16 hex digits (8 bytes)");
            for (k = 0; k < T3_ENTROPY; ++k) {
                unsigned value;
                sscanf(entropy_hex + 2 * k, "%2x", &value);
                source.entropy[k] = (uint8_t)value;
            }
        } else if (!strcmp(opt, "--timeout-ms")) {
            NEED(1);
            timeout_ms = (long)number_arg(opt, argv[++a]);
            if (timeout_ms < 1 || timeout_ms > 10000) die(opt, argv[a], "1..10000 ms");
        } else if (!strcmp(opt, "--v-max")) {
            NEED(1);
            v_max = number_arg(opt, argv[++a]);
        } else if (!strcmp(opt, "--omega-max")) {
            NEED(1);
            omega_max = number_arg(opt, argv[++a]);
        } else if (!strcmp(opt, "--a-max")) {
            NEED(1);
            a_max = number_arg(opt, argv[++a]);
            if (a_max < 0.0) die(opt, argv[a], ">= 0 m/s^2 (0: no limit)");
        } else if (!strcmp(opt, "--alpha-max")) {
            NEED(1);
            alpha_max = number_arg(opt, argv[++a]);
            if (alpha_max < 0.0) die(opt, argv[a], ">= 0 rad/s^2 (0: no limit)");
        } else if (!strcmp(opt, "--hard-stop")) {
            hard_stop = 1;
        } else if (!strcmp(opt, "--duration")) {
            NEED(1);
            duration = number_arg(opt, argv[++a]);
        } else if (!strcmp(opt, "--simulate")) {
            long k, n;
            double v, omega;
            NEED(3);
            n = (long)number_arg(opt, argv[++a]);
            v = number_arg(opt, argv[++a]);
            omega = number_arg(opt, argv[++a]);
            T = plant.T;
            memcpy(x, plant.x0, sizeof x);
            t3_drive_init(&drive, a_max, alpha_max, T);
            for (k = 0; k < n; ++k) {
                double vk = v, omega_k = omega;
                t3_drive_limit(&drive, &vk, &omega_k);
                t3plant_step(&plant, x, k * T, vk, omega_k);
            }
            printf("%.17g %.17g %.17g %lu\n", x[0], x[1], x[2], (unsigned long)drive.limited);
            return 0;
        } else if (!strcmp(opt, "--stats")) {
            NEED(1);
            stats_path = argv[++a];
        } else {
            die("option", opt, "see the usage at the top of t3robot_host.c");
        }
    }
    T = plant.T;
    memcpy(x, plant.x0, sizeof x);
    if (fd < 0) die("port", "", "give --fd N or --port PATH");
    if (auth < 0) die("key", "", "give --key-file F, or --no-auth explicitly");
    urandom = fopen("/dev/urandom", "rb");
    if (urandom == NULL) die("epoch source", "/dev/urandom", strerror(errno));
    if (auth) {
        /* A boot: count it in the EEPROM first (before any epoch uses it). */
        if (eeprom_path) {
            FILE *f = fopen(eeprom_path, "r+b");
            t3_eeprom ee;
            memset(eeprom, 0xFF, sizeof eeprom);
            if (f == NULL) f = fopen(eeprom_path, "w+b");
            if (f == NULL) die("--eeprom", eeprom_path, strerror(errno));
            if (fread(eeprom, 1, sizeof eeprom, f) < sizeof eeprom) {
                rewind(f);
                fwrite(eeprom, 1, sizeof eeprom, f);    /* a new (erased) EEPROM */
            }
            ee.read = ee_read;
            ee.write = ee_write;
            ee.ctx = f;
            ee.base = 0;
            if (t3_bootcount_next(&ee, &source.boot_count) != 0)
                die("--eeprom", eeprom_path, "a boot counter that can count on");
            fclose(f);
        }
        if (!entropy_hex && fread(source.entropy, 1, T3_ENTROPY, urandom) != T3_ENTROPY)
            die("epoch source", "/dev/urandom", "8 readable bytes");
    }
    source.link = &link;
    source.robot_id = (uint16_t)robot_id;
    if (t3_link_init(&link, auth ? key : NULL, key_len, (uint8_t)auth, (uint16_t)robot_id,
                     auth ? derived_epoch : random_epoch, &source,
                     (uint16_t)timeout_ms) != 0)
        die("key", "", "16..64 bytes");
    t3_wipe(key, sizeof key);
    t3_drive_init(&drive, a_max, alpha_max, T);
    fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK);
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    printf("ready\n");
    fflush(stdout);

    {
        double t0 = now_s(), next_step = t0 + T;
        uint8_t out[T3_WIRE_MAX], in[256];
        int first = 1;
        while (!stop_requested) {
            double now = now_s();
            uint32_t now_ms = (uint32_t)((now - t0) * 1000.0);
            struct pollfd pfd;
            ssize_t got;
            int wait_ms = (int)ceil((next_step - now) * 1000.0);
            if (duration > 0.0 && now - t0 >= duration) break;
            if (!first) {
                pfd.fd = fd;
                pfd.events = POLLIN;
                if (poll(&pfd, 1, wait_ms > 0 ? (wait_ms < 5 ? wait_ms : 5) : 0) < 0 &&
                    errno != EINTR)
                    break;
                while ((got = read(fd, in, sizeof in)) > 0) {
                    ssize_t i;
                    t3_command cmd;
                    now_ms = (uint32_t)((now_s() - t0) * 1000.0);
                    for (i = 0; i < got; ++i) t3_link_feed(&link, in[i], now_ms, &cmd);
                }
                if (got < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EIO)
                    read_errors++;
                now = now_s();
                if (now - next_step > 0.5) {       /* stalled: restart the schedule */
                    late_resyncs++;
                    next_step = now;
                }
                if (now < next_step) continue;
            }
            /* One period: the watchdog's command, the robot's limits, the plant, a frame. */
            {
                int16_t vc = 0, wc = 0;
                uint8_t was_driving = link.driving;
                uint32_t wd_before = link.counts.watchdog_stops;
                /* The watchdog at the clock's time (as a firmware's millis()): never before
                 * the arrival of a command fed above, which the unsigned age would read as
                 * 49 days old. */
                uint8_t driving = first ? 0 : t3_link_drive(
                    &link, (uint32_t)((now_s() - t0) * 1000.0), &vc, &wc);
                double v = vc / 1000.0, omega = wc / 1000.0;
                t3_pose pose;
                size_t n;
                ssize_t written;
                if (fabs(v) > v_max || fabs(omega) > omega_max) limited++;
                if (v > v_max) v = v_max;
                if (v < -v_max) v = -v_max;
                if (omega > omega_max) omega = omega_max;
                if (omega < -omega_max) omega = -omega_max;
                if (!driving && hard_stop) t3_drive_hard_stop(&drive);
                t3_drive_limit(&drive, &v, &omega);
                if (driving) parked = 0;
                stops += link.driving != was_driving && was_driving;
                watchdog_stops += link.counts.watchdog_stops - wd_before;
                if (!first) {
                    if (parked) {
                        parked_periods++;
                    } else {
                        t3plant_step(&plant, x, steps * T, v, omega);
                        steps++;
                    }
                    next_step += T;
                }
                applied[0] = v;
                applied[1] = omega;
                first = 0;
                t3_pose_from_si(&pose, x[0], x[1], x[2], v, omega);
                if (link.tick % T3_BLOCK_FRAMES == 0) seal_frames++;
                else telemetry_frames++;
                n = t3_link_next_frame(&link, &pose, out);
                written = write(fd, out, n);
                if (written > 0) bytes_out += (unsigned long)written;
                if (written < (ssize_t)n) tx_lost += n - (written > 0 ? (size_t)written : 0);
            }
        }
    }
    if (stats_path) {
        FILE *f = fopen(stats_path, "w");
        const t3_counts *c = &link.counts;
        if (!f) {
            fprintf(stderr, "t3robot_host: cannot write --stats %s: %s\n", stats_path,
                    strerror(errno));
            return 1;
        }
        fprintf(f, "{\"steps\": %lu, \"parked_periods\": %lu, \"late_resyncs\": %lu, "
                   "\"limited\": %lu, \"drive_limited\": %lu, \"telemetry_frames\": %lu, "
                   "\"seal_frames\": %lu, "
                   "\"bytes_out\": %lu, \"tx_lost\": %lu, \"read_errors\": %lu, "
                   "\"pose\": [%.17g, %.17g, %.17g], \"applied\": [%.17g, %.17g], "
                   "\"stops\": %lu, \"watchdog_stops_total\": %lu, \"epoch\": %lu, "
                   "\"boot_count\": %lu, \"robot_id\": %ld, "
                   "\"failsafe\": %u, \"counts\": {",
                steps, parked_periods, late_resyncs, limited, (unsigned long)drive.limited,
                telemetry_frames, seal_frames,
                bytes_out, tx_lost, read_errors, x[0], x[1], x[2], applied[0], applied[1],
                stops, watchdog_stops, (unsigned long)link.epoch,
                (unsigned long)source.boot_count, robot_id, link.failsafe);
        fprintf(f, "\"accepted\": %lu, \"crc_errors\": %lu, \"mac_errors\": %lu, "
                   "\"sequence_gaps\": %lu, \"replays\": %lu, \"stale\": %lu, "
                   "\"auth_mismatch\": %lu, \"watchdog_stops\": %lu, \"unsynced\": %lu, "
                   "\"window_rejects\": %lu, \"malformed\": %lu, \"failsafe_trips\": %lu, "
                   "\"bytes_in\": %lu, \"overruns\": %lu, \"hello\": %lu, "
                   "\"failsafe_held\": %lu, \"frames_lost\": %lu, \"largest_gap\": %lu, "
                   "\"epochs\": %lu, \"dropped\": %lu}}\n",
                (unsigned long)c->accepted, (unsigned long)c->crc_errors,
                (unsigned long)c->mac_errors, (unsigned long)c->sequence_gaps,
                (unsigned long)c->replays, (unsigned long)c->stale,
                (unsigned long)c->auth_mismatch, (unsigned long)c->watchdog_stops,
                (unsigned long)c->unsynced, (unsigned long)c->window_rejects,
                (unsigned long)c->malformed, (unsigned long)c->failsafe_trips,
                (unsigned long)c->bytes_in, (unsigned long)c->overruns,
                (unsigned long)c->hello, (unsigned long)c->failsafe_held,
                (unsigned long)c->frames_lost, (unsigned long)c->largest_gap,
                (unsigned long)c->epochs, (unsigned long)c->dropped);
        fclose(f);
    }
    return 0;
}
