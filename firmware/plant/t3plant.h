/*
 * The simulated robot body of the host programs (t3robot_host, t3sim): the unicycle of
 * t3mpc_ros.core.plants.UnicyclePlant,
 *     x' = v cos(theta),  y' = v sin(theta) + F(z) + d(t),  theta' = omega,
 * z = (x, tan theta, y), integrated over a sample T with (v, omega) held by classic RK4 in
 * `substeps` sub-steps, and the command-line options that set it up (the ones
 * tools/firmware.py plant_args writes):
 *
 *   [--x0 X Y THETA] [--F KIND COEF I J]... [--d-constant C] [--d-sin AMPLITUDE FREQ_HZ
 *   PHASE]... [--T SECONDS] [--substeps N]
 *
 * KIND is const, linear, sin, cos, square or prod (indices 1..3 into z).  Host code only
 * (doubles, libm): the chip's firmware never sees the plant.
 */
#ifndef T3PLANT_H
#define T3PLANT_H

#define T3PLANT_MAX_TERMS 8
#define T3PLANT_MAX_SINES 8

typedef struct {
    int kind;                  /* index into const, linear, sin, cos, square, prod */
    double coef;
    int i, j;                  /* 0-based indices into z */
} t3plant_term;

typedef struct {
    double x0[3];              /* --x0: the initial (x, y, theta) */
    t3plant_term terms[T3PLANT_MAX_TERMS];
    int n_terms;
    double d_constant;
    double sines[T3PLANT_MAX_SINES][3];   /* amplitude, frequency (Hz), phase */
    int n_sines;
    double T;                  /* the sample (s), default 0.02 */
    int substeps;              /* RK4 sub-steps per sample, default 4 */
} t3plant;

/* The defaults: at the origin, F = 0, d = 0, T = 0.02 s, 4 sub-steps. */
void t3plant_init(t3plant *plant);

/*
 * Read the plant option at argv[*a], if it is one: returns 1 and leaves *a on its last
 * value, or 0 when argv[*a] is no plant option.  A bad value exits with status 2 and a
 * one-line message "PROGRAM: OPTION = 'VALUE' is invalid: WHAT IS ALLOWED".
 */
int t3plant_option(t3plant *plant, const char *program, int argc, char **argv, int *a);

/* A finite number from text, or exit 2 naming the option (shared with the programs). */
double t3plant_number(const char *program, const char *what, const char *text);

/* Exit 2 with "PROGRAM: WHAT = 'VALUE' is invalid: ALLOWED". */
void t3plant_die(const char *program, const char *what, const char *value,
                 const char *allowed);

/* One sample from time t0 with (v, omega) held: x = (x, y, theta) in place. */
void t3plant_step(const t3plant *plant, double x[3], double t0, double v, double omega);

#endif
