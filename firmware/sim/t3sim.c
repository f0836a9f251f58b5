/*
 * t3sim: the robot's firmware on a simulated ATmega328P at 16 MHz, in a closed loop.
 *
 * Loads the firmware ELF (firmware/avr/robot_main.c, built by `python3 tools/firmware.py
 * sim-build`) into simavr, connects its UART0 through simavr's uart_pty part to a
 * pseudo-terminal (the laptop's serial_bridge opens it at 9600 baud), and plays the robot's
 * body on the firmware's plant port: each tick the firmware writes the applied speeds to
 * GPIOR1 and GPIOR0, the unicycle of t3mpc_ros.core.plants.UnicyclePlant
 * (firmware/plant/t3plant.h, the one t3robot_host runs, with the same options; parked until
 * the first driving command) takes one step, and the new pose goes back through GPIOR2.
 * The chip runs paced to the wall clock: it sleeps when ahead; when it falls more than
 * 20 ms behind (this process not scheduled) it pauses for whole ticks rather than race, and
 * goes on at real speed with its ticks at the same phase of the wall clock as before, while
 * the body coasts through the pause: one step per tick missed, at the speeds last applied,
 * as motors keep their PWM and as the Python emulator integrates the steps it missed (the
 * statistics count these pauses, their largest and total length, and the coasted steps).  At exit the
 * statistics also hold the link's counters and the loop's, read from the chip's RAM at the
 * addresses the firmware gave at boot ("counts", "loop").
 *
 *   t3sim --elf FIRMWARE.elf [--x0 X Y THETA] [--F KIND COEF I J]... [--d-constant C]
 *         [--d-sin AMPLITUDE FREQ_HZ PHASE]... [--T 0.02] [--substeps 4]
 *         [--duration S] [--stats FILE] [--link PATH] [--eeprom FILE] [--no-pace]
 *
 * Prints `ready PTY` once the pty is up (and makes --link PATH a symbolic link to it, as
 * t3mpc_ros.robot_emulator --pty does); runs until SIGINT/SIGTERM or --duration (chip
 * seconds), then writes its statistics (JSON) to --stats.  --eeprom FILE: the chip's 1 KB
 * EEPROM is read from FILE (a missing or short file: erased, 0xFF) and written back at the
 * end, so that runs are boots of one chip (the boot counter, t3_bootcount.h).  Exit 0, or 2
 * with a one-line message on bad arguments, 1 when the firmware crashed.
 */
#define _DEFAULT_SOURCE
#include <errno.h>
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_io.h>
#include <avr_eeprom.h>
#include <uart_pty.h>

#include "t3plant.h"

#define CPU_HZ 16000000UL
#define GPIOR0_ADDR 0x3E
#define GPIOR1_ADDR 0x4A
#define GPIOR2_ADDR 0x4B
#define PORT_STEP 1
#define PORT_BOOT 2
#define PORT_HALT 3
#define PORT_EPOCH 4
#define PORT_COUNTERS 5
#define MAX_BOOTS 16
#define EEPROM_BYTES 1024
#define CATCH_UP_S 0.02   /* the chip runs ahead of its pace to make up at most this */
#define TICK_S 0.02       /* the firmware's tick: a pause is a whole number of them */
/* t3_counts (t3link.h), 20 uint32_t in this order, and t3_robot's loop counters. */
static const char *const COUNT_NAMES[] = {
    "accepted", "crc_errors", "mac_errors", "sequence_gaps", "replays", "stale",
    "auth_mismatch", "watchdog_stops", "unsynced", "window_rejects", "malformed",
    "failsafe_trips", "bytes_in", "overruns", "hello", "failsafe_held", "frames_lost",
    "largest_gap", "epochs", "dropped"};
static const char *const LOOP_NAMES[] = {"ticks", "late_ticks", "units", "capped", "guarded"};
#define N_COUNTS (sizeof COUNT_NAMES / sizeof COUNT_NAMES[0])
#define N_LOOP (sizeof LOOP_NAMES / sizeof LOOP_NAMES[0])
#define PROGRAM "t3sim"

static t3plant model;

/* The plant and what the harness saw of the firmware. */
static struct {
    double x[3];
    double v, omega;
    uint8_t port_in[9];
    int n_in;
    uint8_t pose_out[12];
    int n_out;
    int parked, driving;
    unsigned long steps, coasted, parked_periods, boots, halts, stops, port_errors, boots_motors_off,
        halts_motors_off;
    uint64_t last_step_cycle;
    uint64_t step_gap_max, step_gap_min;
    /* Per boot (PORT_EPOCH): the boot count, the epoch, the watchdog's entropy samples. */
    uint32_t boot_count[MAX_BOOTS], epoch[MAX_BOOTS];
    uint8_t entropy_samples[MAX_BOOTS];
    int n_epochs;
    /* PORT_COUNTERS: where the link's and the loop's counters are in the chip's RAM. */
    uint16_t counts_addr, loop_addr;
} plant = {.parked = 1, .step_gap_min = UINT64_MAX};

static volatile sig_atomic_t stop_requested;

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

#define die(what, value, allowed) t3plant_die(PROGRAM, what, value, allowed)
#define number_arg(what, text) t3plant_number(PROGRAM, what, text)

static float get_float(const uint8_t *p)
{
    float f;
    memcpy(&f, p, sizeof f);     /* AVR floats are IEEE binary32, little endian as here */
    return f;
}

/* GPIOR1: the tick's bytes (driving, v float, omega float). */
static void port_byte(struct avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)param;
    avr->data[addr] = v;
    if (plant.n_in < (int)sizeof plant.port_in) plant.port_in[plant.n_in++] = v;
    else plant.port_errors++;
}

/* GPIOR0: a command of the firmware. */
static void port_command(struct avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)param;
    avr->data[addr] = v;
    if (v == PORT_BOOT) {
        /* The firmware wrote zero speeds (not driving, 0.0f, 0.0f) before anything else. */
        int k, zero = plant.n_in == (int)sizeof plant.port_in;
        for (k = 0; zero && k < plant.n_in; ++k) zero = plant.port_in[k] == 0;
        plant.boots_motors_off += zero;
        plant.boots++;
        plant.driving = 0;
        plant.v = plant.omega = 0.0;
        plant.n_in = plant.n_out = 0;
        return;
    }
    if (v == PORT_HALT) {
        int k, zero = plant.n_in == (int)sizeof plant.port_in;
        for (k = 0; zero && k < plant.n_in; ++k) zero = plant.port_in[k] == 0;
        plant.halts++;
        plant.halts_motors_off += zero;     /* it wrote zero speeds before halting */
        plant.n_in = 0;
        plant.driving = 0;
        plant.v = plant.omega = 0.0;
        return;
    }
    if (v == PORT_EPOCH) {
        if (plant.n_in != (int)sizeof plant.port_in || plant.n_epochs == MAX_BOOTS) {
            plant.port_errors++;
        } else {
            memcpy(&plant.boot_count[plant.n_epochs], plant.port_in, 4);   /* LE, as here */
            memcpy(&plant.epoch[plant.n_epochs], plant.port_in + 4, 4);
            plant.entropy_samples[plant.n_epochs++] = plant.port_in[8];
        }
        plant.n_in = 0;
        return;
    }
    if (v == PORT_COUNTERS) {
        /* The two addresses (u16 LE) and sizeof(t3_counts), which must be this layout's. */
        if (plant.n_in != 5 || plant.port_in[4] != 4 * N_COUNTS) {
            plant.port_errors++;
        } else {
            plant.counts_addr = (uint16_t)(plant.port_in[0] | plant.port_in[1] << 8);
            plant.loop_addr = (uint16_t)(plant.port_in[2] | plant.port_in[3] << 8);
        }
        plant.n_in = 0;
        return;
    }
    if (v != PORT_STEP) return;
    if (plant.n_in != (int)sizeof plant.port_in) {
        plant.port_errors++;
        plant.n_in = 0;
        return;
    }
    {
        int driving = plant.port_in[0] != 0;
        float state[3];
        plant.v = get_float(plant.port_in + 1);
        plant.omega = get_float(plant.port_in + 5);
        plant.n_in = 0;
        if (plant.driving && !driving) plant.stops++;
        plant.driving = driving;
        if (driving) plant.parked = 0;
        if (plant.parked) {
            plant.parked_periods++;
        } else {
            t3plant_step(&model, plant.x, plant.steps * model.T, plant.v, plant.omega);
            plant.steps++;
        }
        if (plant.last_step_cycle) {
            uint64_t gap = avr->cycle - plant.last_step_cycle;
            if (gap > plant.step_gap_max) plant.step_gap_max = gap;
            if (gap < plant.step_gap_min) plant.step_gap_min = gap;
        }
        plant.last_step_cycle = avr->cycle;
        state[0] = (float)plant.x[0];
        state[1] = (float)plant.x[1];
        state[2] = (float)plant.x[2];
        memcpy(plant.pose_out, state, sizeof state);
        plant.n_out = 0;
    }
}

/* GPIOR2: the pose, a byte per read. */
static uint8_t port_pose(struct avr_t *avr, avr_io_addr_t addr, void *param)
{
    (void)avr;
    (void)addr;
    (void)param;
    if (plant.n_out >= (int)sizeof plant.pose_out) {
        plant.port_errors++;
        return 0;
    }
    return plant.pose_out[plant.n_out++];
}

/* simavr sleeps the wall clock through the chip's sleeps; this harness paces itself. */
static void no_sleep(struct avr_t *avr, avr_cycle_count_t how_long)
{
    (void)avr;
    (void)how_long;
}

/* A uint32_t of the chip's RAM (little endian), at a data-space address. */
static uint32_t ram32(const avr_t *avr, uint16_t addr)
{
    const uint8_t *p = avr->data + addr;
    if (addr + 4u > avr->ramend + 1u) return 0;
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

int main(int argc, char **argv)
{
    const char *elf_path = NULL, *stats_path = NULL, *link_path = NULL, *eeprom_path = NULL;
    static uint8_t eeprom[EEPROM_BYTES];
    double duration = 0.0, behind_max = 0.0, t0, wall = 0.0;
    int pace = 1, a, state = cpu_Running, crashed = 0;
    double behind_total = 0.0;
    unsigned long behind_events = 0;
    elf_firmware_t firmware;
    avr_t *avr;
    static uart_pty_t pty;
    uint64_t c0;

    memset(&firmware, 0, sizeof firmware);
    t3plant_init(&model);
    for (a = 1; a < argc; ++a) {
        const char *opt = argv[a];
#define NEED(k) do { if (a + (k) >= argc) die(opt, "", "needs more values"); } while (0)
        if (t3plant_option(&model, PROGRAM, argc, argv, &a)) {
            if (!strcmp(opt, "--T") && model.T != 0.02)
                die(opt, argv[a], "0.02 s (the firmware's tick)");
        } else if (!strcmp(opt, "--elf")) {
            NEED(1);
            elf_path = argv[++a];
        } else if (!strcmp(opt, "--duration")) {
            NEED(1);
            duration = number_arg(opt, argv[++a]);
            if (duration < 0.0) die(opt, argv[a], ">= 0 s (0: until a signal)");
        } else if (!strcmp(opt, "--stats")) {
            NEED(1);
            stats_path = argv[++a];
        } else if (!strcmp(opt, "--eeprom")) {
            NEED(1);
            eeprom_path = argv[++a];
        } else if (!strcmp(opt, "--link")) {
            NEED(1);
            link_path = argv[++a];
        } else if (!strcmp(opt, "--no-pace")) {
            pace = 0;
        } else {
            die("option", opt, "see the usage at the top of t3sim.c");
        }
    }
    memcpy(plant.x, model.x0, sizeof plant.x);
    if (elf_path == NULL) die("--elf", "", "the firmware ELF (tools/firmware.py sim-build)");
    if (elf_read_firmware(elf_path, &firmware) != 0)
        die("--elf", elf_path, "a readable AVR ELF");
    avr = avr_make_mcu_by_name("atmega328p");
    if (avr == NULL) die("mcu", "atmega328p", "a part simavr knows");
    avr_init(avr);
    avr_load_firmware(avr, &firmware);
    if (eeprom_path) {
        /* The chip's EEPROM from the file (erased, 0xFF, where the file is short or new). */
        avr_eeprom_desc_t desc = {eeprom, 0, EEPROM_BYTES};
        FILE *f = fopen(eeprom_path, "rb");
        memset(eeprom, 0xFF, sizeof eeprom);
        if (f) {
            if (fread(eeprom, 1, sizeof eeprom, f) == 0 && ferror(f))
                die("--eeprom", eeprom_path, strerror(errno));
            fclose(f);
        } else if (errno != ENOENT) {
            die("--eeprom", eeprom_path, strerror(errno));
        }
        avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &desc);
    }
    avr->frequency = CPU_HZ;
    avr->log = 0;
    avr->sleep = no_sleep;
    avr_register_io_write(avr, GPIOR0_ADDR, port_command, NULL);
    avr_register_io_write(avr, GPIOR1_ADDR, port_byte, NULL);
    avr_register_io_read(avr, GPIOR2_ADDR, port_pose, NULL);
    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, '0');
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    if (link_path) {
        unlink(link_path);
        if (symlink(pty.port[0].slavename, link_path) != 0)
            die("--link", link_path, strerror(errno));
    }
    printf("ready %s\n", pty.port[0].slavename);
    fflush(stdout);

    t0 = now_s();
    c0 = avr->cycle;
    while (!stop_requested) {
        /* One millisecond of the chip, then the wall clock. */
        uint64_t until = avr->cycle + CPU_HZ / 1000;
        double chip;
        while (avr->cycle < until) {
            state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed) break;
        }
        if (state == cpu_Done || state == cpu_Crashed) {
            crashed = state == cpu_Crashed;
            break;
        }
        chip = (double)(avr->cycle - c0) / CPU_HZ;
        if (duration > 0.0 && chip >= duration) break;
        if (!pace) continue;
        wall = now_s() - t0;
        if (chip > wall) {
            struct timespec ts;
            double ahead = chip - wall;
            ts.tv_sec = (time_t)ahead;
            ts.tv_nsec = (long)((ahead - (double)ts.tv_sec) * 1e9);
            nanosleep(&ts, NULL);
        } else if (wall - chip > CATCH_UP_S) {
            /* Behind (this process was not scheduled): the chip does not race to catch up,
             * which would squeeze the laptop's 50 Hz commands into fewer of its ticks and
             * trip its watchdog; it goes on at real speed from now, as after a pause. */
            double behind = wall - chip;
            /* The pause is rounded up to whole ticks, so that the chip's ticks keep their
             * phase against the wall clock, and so against the laptop's 50 Hz sends:
             * where a command lands in the tick decides the tick it acts at. */
            double pause = ceil(behind / TICK_S - 1e-9) * TICK_S;
            behind_events++;
            behind_total += pause;
            if (behind > behind_max) behind_max = behind;
            if (behind > 0.1)
                fprintf(stderr, "t3sim: the chip fell %.0f ms behind the wall clock (not "
                                "scheduled); it goes on from now\n", 1000.0 * behind);
            t0 += pause;
            /* The body does not stop with the simulation: it moves on at the applied speeds
             * for the ticks the chip missed (the laptop's reference goes on meanwhile). */
            if (!plant.parked) {
                int missed = (int)(pause / TICK_S + 0.5);
                while (missed-- > 0) {
                    t3plant_step(&model, plant.x, plant.steps * model.T, plant.v, plant.omega);
                    plant.steps++;
                    plant.coasted++;
                }
            }
        }
    }
    wall = now_s() - t0;
    if (link_path) unlink(link_path);
    /* No uart_pty_stop: it joins the pty thread after a SIGINT, which this program's own
     * handler catches, so the join never returns; the process's exit closes the pty. */
    if (eeprom_path) {
        avr_eeprom_desc_t desc = {eeprom, 0, EEPROM_BYTES};
        FILE *f = fopen(eeprom_path, "wb");
        avr_ioctl(avr, AVR_IOCTL_EEPROM_GET, &desc);
        if (!f || fwrite(eeprom, 1, sizeof eeprom, f) != sizeof eeprom) {
            fprintf(stderr, "t3sim: cannot write --eeprom %s: %s\n", eeprom_path,
                    strerror(errno));
            return 1;
        }
        fclose(f);
    }
    if (stats_path) {
        FILE *f = fopen(stats_path, "w");
        int k;
        if (!f) {
            fprintf(stderr, "t3sim: cannot write --stats %s: %s\n", stats_path, strerror(errno));
            return 1;
        }
        /* Per boot: "boot_counts", "epochs", "entropy_samples". */
        fprintf(f, "{\"boot_counts\": [");
        for (k = 0; k < plant.n_epochs; ++k)
            fprintf(f, "%s%lu", k ? ", " : "", (unsigned long)plant.boot_count[k]);
        fprintf(f, "], \"epochs\": [");
        for (k = 0; k < plant.n_epochs; ++k)
            fprintf(f, "%s%lu", k ? ", " : "", (unsigned long)plant.epoch[k]);
        fprintf(f, "], \"entropy_samples\": [");
        for (k = 0; k < plant.n_epochs; ++k)
            fprintf(f, "%s%u", k ? ", " : "", (unsigned)plant.entropy_samples[k]);
        fprintf(f, "], \"counts\": {");
        for (k = 0; k < (int)N_COUNTS && plant.counts_addr; ++k)
            fprintf(f, "%s\"%s\": %lu", k ? ", " : "", COUNT_NAMES[k],
                    (unsigned long)ram32(avr, plant.counts_addr + 4 * k));
        fprintf(f, "}, \"loop\": {");
        for (k = 0; k < (int)N_LOOP && plant.loop_addr; ++k)
            fprintf(f, "%s\"%s\": %lu", k ? ", " : "", LOOP_NAMES[k],
                    (unsigned long)ram32(avr, plant.loop_addr + 4 * k));
        fprintf(f, "}, ");
        fprintf(f, "\"steps\": %lu, \"coasted_steps\": %lu, \"parked_periods\": %lu, \"boots\": %lu, "
                   "\"boots_motors_off\": %lu, \"halts\": %lu, \"halts_motors_off\": %lu, "
                   "\"stops\": %lu, \"port_errors\": %lu, \"driving\": %d, "
                   "\"pose\": [%.17g, %.17g, %.17g], \"applied\": [%.17g, %.17g], "
                   "\"step_gap_max_cycles\": %llu, \"step_gap_min_cycles\": %llu, "
                   "\"chip_seconds\": %.6f, \"wall_seconds\": %.6f, "
                   "\"behind_max_s\": %.6f, \"behind_total_s\": %.6f, \"behind_events\": %lu, "
                   "\"crashed\": %d}\n",
                plant.steps, plant.coasted, plant.parked_periods, plant.boots,
                plant.boots_motors_off, plant.halts, plant.halts_motors_off, plant.stops,
                plant.port_errors, plant.driving, plant.x[0], plant.x[1], plant.x[2],
                plant.v, plant.omega, (unsigned long long)plant.step_gap_max,
                (unsigned long long)(plant.step_gap_min == UINT64_MAX ? 0 : plant.step_gap_min),
                (double)(avr->cycle - c0) / CPU_HZ, wall, behind_max, behind_total, behind_events,
                crashed);
        fclose(f);
    }
    if (crashed) {
        fprintf(stderr, "t3sim: the firmware crashed at pc 0x%x\n", (unsigned)avr->pc);
        return 1;
    }
    return 0;
}
