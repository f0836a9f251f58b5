/* t3_drive: the robot drive's acceleration limits (part of t3link; docs/realtime.md).
 *
 * The laptop's controller bounds each command's change from the command it sent before,
 * but over a radio a command can come late: the one before stays applied for one more
 * tick, and the next one is then a jump of two of the controller's steps from what the
 * wheels had.  Only the robot knows what it applied, so only the robot can keep the
 * limits: each tick the applied speeds move at most a_max T (v) and alpha_max T (omega)
 * from those applied over the tick before, whatever was commanded.  ros2_control's
 * diff_drive_controller has the same speed limiter, and t3mpc_ros's simulated plant and
 * robot emulator apply this one (core.plants.DriveLimiter), so all three agree bit for bit
 * on a host with 64-bit doubles.
 *
 * A stop (STOP, the watchdog's timeout, the fail-safe) is limited too: the robot ramps
 * down at its deceleration limit (from 1 m/s at 1 m/s^2: 1 s and 0.5 m).  A firmware that
 * must stop at once calls t3_drive_hard_stop when t3_link_drive returns 0.
 */
#ifndef T3_DRIVE_H
#define T3_DRIVE_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
    double step_v, step_omega;  /* largest change per tick [m/s, rad/s]; 0: no limit */
    double v, omega;            /* the speeds applied over the last tick */
    uint32_t limited;           /* ticks whose speeds were moved */
} t3_drive;

/* A change beyond the step by less than this is rounding, not limited (as in Python). */
#define T3_DRIVE_TOLERANCE 1e-9

/* At rest; a_max [m/s^2] and alpha_max [rad/s^2] of 0 (or below) are no limit; T [s] is
 * the tick. */
void t3_drive_init(t3_drive *drive, double a_max, double alpha_max, double T);
/* The speeds to apply over this tick, in place of the commanded *v, *omega; returns 1
 * when it moved either (and counts the tick in limited). */
uint8_t t3_drive_limit(t3_drive *drive, double *v, double *omega);
/* Forget the applied speeds: the next tick starts from rest (a hard stop). */
void t3_drive_hard_stop(t3_drive *drive);

#ifdef __cplusplus
}
#endif

#endif
