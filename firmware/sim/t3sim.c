/*
 * t3sim: the robot's firmware on a simulated ATmega328P at 16 MHz, in a closed loop.
 *
 * Loads the firmware ELF (firmware/avr/robot_main.c, built by `python3 tools/firmware.py
 * sim-build`) into simavr, connects its UART0 through simavr's uart_pty part to a
 * pseudo-terminal (the laptop's serial_bridge opens it at 9600 baud), and plays the robot's
 * body on the firmware's plant port: each tick the firmware writes the applied speeds to
 * GPIOR1 and GPIOR0, the unicycle of t3mpc_ros.core.plants.UnicyclePlant (as in
 * firmware/host/t3robot_host.c: x' = v cos(theta), y' = v sin(theta) + F(z) + d(t),
 * theta' = omega, z = (x, tan theta, y), RK4 with the input held over T; parked until the
 * first driving command) takes one step, and the new pose goes back through GPIOR2.
 * The chip runs paced to the wall clock: it sleeps when ahead; when it falls more than
 * 20 ms behind (this process not scheduled) it goes on at real speed from there rather than
 * race (the statistics count these pauses and their largest and total length).
 *
 *   t3sim --elf FIRMWARE.elf [--x0 X Y THETA] [--F KIND COEF I J]... [--d-constant C]
 *         [--d-sin AMPLITUDE FREQ_HZ PHASE]... [--T 0.02] [--substeps 4]
 *         [--duration S] [--stats FILE] [--link PATH] [--no-pace]
 *
 * Prints `ready PTY` once the pty is up (and makes --link PATH a symbolic link to it, as
 * t3mpc_ros.robot_emulator --pty does); runs until SIGINT/SIGTERM or --duration (chip
 * seconds), then writes its statistics (JSON) to --stats.  Exit 0, or 2 with a one-line
 * message on bad arguments, 1 when the firmware crashed.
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
#include <uart_pty.h>

#define CPU_HZ 16000000UL
#define GPIOR0_ADDR 0x3E
#define GPIOR1_ADDR 0x4A
#define GPIOR2_ADDR 0x4B
#define PORT_STEP 1
#define PORT_BOOT 2
#define PORT_HALT 3
#define CATCH_UP_S 0.02   /* the chip runs ahead of its pace to make up at most this */
#define MAX_TERMS 8
#define MAX_SINES 8

static const char *const kinds[] = {"const", "linear", "sin", "cos", "square", "prod"};

static struct {
    int kind[MAX_TERMS], i[MAX_TERMS], j[MAX_TERMS];
    double coef[MAX_TERMS];
    int n_terms;
    double d_constant;
    double sines[MAX_SINES][3];
    int n_sines;
    double T;
    int substeps;
} model = {.T = 0.02, .substeps = 4};

/* The plant and what the harness saw of the firmware. */
static struct {
    double x[3];
    double v, omega;
    uint8_t port_in[9];
    int n_in;
    uint8_t pose_out[12];
    int n_out;
    int parked, driving;
    unsigned long steps, parked_periods, boots, halts, stops, port_errors, boots_motors_off,
        halts_motors_off;
    uint64_t last_step_cycle;
    uint64_t step_gap_max, step_gap_min;
} plant = {.parked = 1, .step_gap_min = UINT64_MAX};

static volatile sig_atomic_t stop_requested;

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

static void die(const char *what, const char *value, const char *allowed)
{
    fprintf(stderr, "t3sim: %s = '%s' is invalid: %s\n", what, value, allowed);
    exit(2);
}

static double number_arg(const char *what, const char *text)
{
    char *end;
    double value = strtod(text, &end);
    if (*text == '\0' || *end != '\0' || !isfinite(value)) die(what, text, "a finite number");
    return value;
}

static double F_value(const double z[3])
{
    double total = 0.0;
    int n;
    for (n = 0; n < model.n_terms; ++n) {
        double a = z[model.i[n]], b = z[model.j[n]], c = model.coef[n];
        switch (model.kind[n]) {
        case 0: total += c; break;
        case 1: total += c * a; break;
        case 2: total += c * sin(a); break;
        case 3: total += c * cos(a); break;
        case 4: total += c * a * a; break;
        default: total += c * a * b; break;
        }
    }
    return total;
}

static void deriv(double t, const double x[3], double v, double omega, double out[3])
{
    double z[3], d = model.d_constant;
    int n;
    for (n = 0; n < model.n_sines; ++n)
        d += model.sines[n][0] *
             sin(2.0 * 3.141592653589793 * model.sines[n][1] * t + model.sines[n][2]);
    z[0] = x[0];
    z[1] = tan(x[2]);
    z[2] = x[1];
    out[0] = v * cos(x[2]);
    out[1] = v * sin(x[2]) + F_value(z) + d;
    out[2] = omega;
}

/* One sample T with (v, omega) held: classic RK4 with `substeps` sub-steps. */
static void plant_step(double x[3], double t0, double v, double omega)
{
    double h = model.T / model.substeps, k1[3], k2[3], k3[3], k4[3], tmp[3];
    int m, i;
    for (m = 0; m < model.substeps; ++m) {
        double ts = t0 + m * h;
        deriv(ts, x, v, omega, k1);
        for (i = 0; i < 3; ++i) tmp[i] = x[i] + 0.5 * h * k1[i];
        deriv(ts + 0.5 * h, tmp, v, omega, k2);
        for (i = 0; i < 3; ++i) tmp[i] = x[i] + 0.5 * h * k2[i];
        deriv(ts + 0.5 * h, tmp, v, omega, k3);
        for (i = 0; i < 3; ++i) tmp[i] = x[i] + h * k3[i];
        deriv(ts + h, tmp, v, omega, k4);
        for (i = 0; i < 3; ++i) x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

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
            plant_step(plant.x, plant.steps * model.T, plant.v, plant.omega);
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

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

int main(int argc, char **argv)
{
    const char *elf_path = NULL, *stats_path = NULL, *link_path = NULL;
    double duration = 0.0, behind_max = 0.0, t0, wall = 0.0;
    int pace = 1, a, state = cpu_Running, crashed = 0;
    double behind_total = 0.0;
    unsigned long behind_events = 0;
    elf_firmware_t firmware;
    avr_t *avr;
    static uart_pty_t pty;
    uint64_t c0;

    memset(&firmware, 0, sizeof firmware);
    for (a = 1; a < argc; ++a) {
        const char *opt = argv[a];
#define NEED(k) do { if (a + (k) >= argc) die(opt, "", "needs more values"); } while (0)
        if (!strcmp(opt, "--elf")) {
            NEED(1);
            elf_path = argv[++a];
        } else if (!strcmp(opt, "--x0")) {
            NEED(3);
            plant.x[0] = number_arg(opt, argv[++a]);
            plant.x[1] = number_arg(opt, argv[++a]);
            plant.x[2] = number_arg(opt, argv[++a]);
        } else if (!strcmp(opt, "--F")) {
            int k, n = model.n_terms;
            NEED(4);
            if (n == MAX_TERMS) die(opt, argv[a + 1], "at most 8 terms");
            for (k = 0; k < 6 && strcmp(argv[a + 1], kinds[k]); ++k) {}
            if (k == 6) die(opt, argv[a + 1], "const, linear, sin, cos, square or prod");
            model.kind[n] = k;
            model.coef[n] = number_arg(opt, argv[a + 2]);
            model.i[n] = (int)number_arg(opt, argv[a + 3]) - 1;
            model.j[n] = (int)number_arg(opt, argv[a + 4]) - 1;
            if (model.i[n] < 0 || model.i[n] > 2 || model.j[n] < 0 || model.j[n] > 2)
                die(opt, argv[a + 3], "indices I and J in 1..3");
            model.n_terms++;
            a += 4;
        } else if (!strcmp(opt, "--d-constant")) {
            NEED(1);
            model.d_constant = number_arg(opt, argv[++a]);
        } else if (!strcmp(opt, "--d-sin")) {
            NEED(3);
            if (model.n_sines == MAX_SINES) die(opt, argv[a + 1], "at most 8 sinusoids");
            model.sines[model.n_sines][0] = number_arg(opt, argv[++a]);
            model.sines[model.n_sines][1] = number_arg(opt, argv[++a]);
            model.sines[model.n_sines][2] = number_arg(opt, argv[++a]);
            model.n_sines++;
        } else if (!strcmp(opt, "--T")) {
            NEED(1);
            model.T = number_arg(opt, argv[++a]);
            if (model.T != 0.02) die(opt, argv[a], "0.02 s (the firmware's tick)");
        } else if (!strcmp(opt, "--substeps")) {
            NEED(1);
            model.substeps = (int)number_arg(opt, argv[++a]);
            if (model.substeps < 1 || model.substeps > 1000)
                die(opt, argv[a], "an integer in 1..1000");
        } else if (!strcmp(opt, "--duration")) {
            NEED(1);
            duration = number_arg(opt, argv[++a]);
            if (duration < 0.0) die(opt, argv[a], ">= 0 s (0: until a signal)");
        } else if (!strcmp(opt, "--stats")) {
            NEED(1);
            stats_path = argv[++a];
        } else if (!strcmp(opt, "--link")) {
            NEED(1);
            link_path = argv[++a];
        } else if (!strcmp(opt, "--no-pace")) {
            pace = 0;
        } else {
            die("option", opt, "see the usage at the top of t3sim.c");
        }
    }
    if (elf_path == NULL) die("--elf", "", "the firmware ELF (tools/firmware.py sim-build)");
    if (elf_read_firmware(elf_path, &firmware) != 0)
        die("--elf", elf_path, "a readable AVR ELF");
    avr = avr_make_mcu_by_name("atmega328p");
    if (avr == NULL) die("mcu", "atmega328p", "a part simavr knows");
    avr_init(avr);
    avr_load_firmware(avr, &firmware);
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
            behind_events++;
            behind_total += behind;
            if (behind > behind_max) behind_max = behind;
            if (behind > 0.1)
                fprintf(stderr, "t3sim: the chip fell %.0f ms behind the wall clock (not "
                                "scheduled); it goes on from now\n", 1000.0 * behind);
            t0 += behind;
        }
    }
    wall = now_s() - t0;
    if (link_path) unlink(link_path);
    /* No uart_pty_stop: it joins the pty thread after a SIGINT, which this program's own
     * handler catches, so the join never returns; the process's exit closes the pty. */
    if (stats_path) {
        FILE *f = fopen(stats_path, "w");
        if (!f) {
            fprintf(stderr, "t3sim: cannot write --stats %s: %s\n", stats_path, strerror(errno));
            return 1;
        }
        fprintf(f, "{\"steps\": %lu, \"parked_periods\": %lu, \"boots\": %lu, "
                   "\"boots_motors_off\": %lu, \"halts\": %lu, \"halts_motors_off\": %lu, "
                   "\"stops\": %lu, \"port_errors\": %lu, \"driving\": %d, "
                   "\"pose\": [%.17g, %.17g, %.17g], \"applied\": [%.17g, %.17g], "
                   "\"step_gap_max_cycles\": %llu, \"step_gap_min_cycles\": %llu, "
                   "\"chip_seconds\": %.6f, \"wall_seconds\": %.6f, "
                   "\"behind_max_s\": %.6f, \"behind_total_s\": %.6f, \"behind_events\": %lu, "
                   "\"crashed\": %d}\n",
                plant.steps, plant.parked_periods, plant.boots, plant.boots_motors_off,
                plant.halts, plant.halts_motors_off, plant.stops,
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
