/* The unicycle of the host programs and its options, see t3plant.h. */
#include "t3plant.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static const char *const kinds[] = {"const", "linear", "sin", "cos", "square", "prod"};

void t3plant_init(t3plant *plant)
{
    memset(plant, 0, sizeof *plant);
    plant->T = 0.02;
    plant->substeps = 4;
}

void t3plant_die(const char *program, const char *what, const char *value, const char *allowed)
{
    fprintf(stderr, "%s: %s = '%s' is invalid: %s\n", program, what, value, allowed);
    exit(2);
}

double t3plant_number(const char *program, const char *what, const char *text)
{
    char *end;
    double value = strtod(text, &end);
    if (*text == '\0' || *end != '\0' || !isfinite(value))
        t3plant_die(program, what, text, "a finite number");
    return value;
}

int t3plant_option(t3plant *plant, const char *program, int argc, char **argv, int *a)
{
    const char *opt = argv[*a];
    int k, n;
    static const struct {
        const char *name;
        int values;
    } options[] = {{"--x0", 3}, {"--F", 4}, {"--d-constant", 1}, {"--d-sin", 3},
                   {"--T", 1}, {"--substeps", 1}};
    for (k = 0; k < 6 && strcmp(opt, options[k].name); ++k) {}
    if (k == 6) return 0;
    if (*a + options[k].values >= argc) t3plant_die(program, opt, "", "needs more values");
#define VALUE(m) t3plant_number(program, opt, argv[*a + (m)])
    switch (k) {
    case 0:
        plant->x0[0] = VALUE(1);
        plant->x0[1] = VALUE(2);
        plant->x0[2] = VALUE(3);
        break;
    case 1:
        n = plant->n_terms;
        if (n == T3PLANT_MAX_TERMS) t3plant_die(program, opt, argv[*a + 1], "at most 8 terms");
        for (k = 0; k < 6 && strcmp(argv[*a + 1], kinds[k]); ++k) {}
        if (k == 6)
            t3plant_die(program, opt, argv[*a + 1], "const, linear, sin, cos, square or prod");
        plant->terms[n].kind = k;
        plant->terms[n].coef = VALUE(2);
        plant->terms[n].i = (int)VALUE(3) - 1;
        plant->terms[n].j = (int)VALUE(4) - 1;
        if (plant->terms[n].i < 0 || plant->terms[n].i > 2 || plant->terms[n].j < 0 ||
            plant->terms[n].j > 2)
            t3plant_die(program, opt, argv[*a + 3], "indices I and J in 1..3");
        plant->n_terms++;
        k = 1;
        break;
    case 2:
        plant->d_constant = VALUE(1);
        break;
    case 3:
        n = plant->n_sines;
        if (n == T3PLANT_MAX_SINES)
            t3plant_die(program, opt, argv[*a + 1], "at most 8 sinusoids");
        plant->sines[n][0] = VALUE(1);
        plant->sines[n][1] = VALUE(2);
        plant->sines[n][2] = VALUE(3);
        plant->n_sines++;
        break;
    case 4:
        /* Each program checks T against its own tick (t3sim: the firmware's 0.02 s). */
        plant->T = VALUE(1);
        if (!(plant->T > 0.0)) t3plant_die(program, opt, argv[*a + 1], "> 0 s");
        break;
    default:
        plant->substeps = (int)VALUE(1);
        if (plant->substeps < 1 || plant->substeps > 1000 || plant->substeps != VALUE(1))
            t3plant_die(program, opt, argv[*a + 1], "an integer in 1..1000");
        break;
    }
#undef VALUE
    *a += options[k].values;
    return 1;
}

static double F_value(const t3plant *plant, const double z[3])
{
    double total = 0.0;
    int n;
    for (n = 0; n < plant->n_terms; ++n) {
        const t3plant_term *t = &plant->terms[n];
        switch (t->kind) {
        case 0: total += t->coef; break;
        case 1: total += t->coef * z[t->i]; break;
        case 2: total += t->coef * sin(z[t->i]); break;
        case 3: total += t->coef * cos(z[t->i]); break;
        case 4: total += t->coef * z[t->i] * z[t->i]; break;
        default: total += t->coef * z[t->i] * z[t->j]; break;
        }
    }
    return total;
}

static double d_smooth(const t3plant *plant, double t)
{
    double total = plant->d_constant;
    int n;
    for (n = 0; n < plant->n_sines; ++n)
        total += plant->sines[n][0] *
                 sin(2.0 * 3.141592653589793 * plant->sines[n][1] * t + plant->sines[n][2]);
    return total;
}

static void deriv(const t3plant *plant, double t, const double x[3], double v, double omega,
                  double out[3])
{
    double z[3];
    z[0] = x[0];
    z[1] = tan(x[2]);
    z[2] = x[1];
    out[0] = v * cos(x[2]);
    out[1] = v * sin(x[2]) + F_value(plant, z) + d_smooth(plant, t);
    out[2] = omega;
}

void t3plant_step(const t3plant *plant, double x[3], double t0, double v, double omega)
{
    double h = plant->T / plant->substeps, k1[3], k2[3], k3[3], k4[3], tmp[3];
    int m, i;
    for (m = 0; m < plant->substeps; ++m) {
        double ts = t0 + m * h;
        deriv(plant, ts, x, v, omega, k1);
        for (i = 0; i < 3; ++i) tmp[i] = x[i] + 0.5 * h * k1[i];
        deriv(plant, ts + 0.5 * h, tmp, v, omega, k2);
        for (i = 0; i < 3; ++i) tmp[i] = x[i] + 0.5 * h * k2[i];
        deriv(plant, ts + 0.5 * h, tmp, v, omega, k3);
        for (i = 0; i < 3; ++i) tmp[i] = x[i] + h * k3[i];
        deriv(plant, ts + h, tmp, v, omega, k4);
        for (i = 0; i < 3; ++i) x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}
