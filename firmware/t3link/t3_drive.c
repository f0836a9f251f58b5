/* t3_drive: the robot drive's acceleration limits (see t3_drive.h). */
#include "t3_drive.h"

#include <math.h>

void t3_drive_init(t3_drive *drive, double a_max, double alpha_max, double T)
{
    drive->step_v = a_max > 0.0 ? a_max * T : 0.0;
    drive->step_omega = alpha_max > 0.0 ? alpha_max * T : 0.0;
    drive->v = drive->omega = 0.0;
    drive->limited = 0;
}

/* One speed: moved to within step of the one applied before (step 0: unchanged). */
static uint8_t limit_one(double *value, double *applied, double step)
{
    double change = *value - *applied;
    uint8_t moved = 0;
    if (step > 0.0 && fabs(change) - step > T3_DRIVE_TOLERANCE) {
        *value = *applied + (change > 0.0 ? step : -step);
        moved = 1;
    }
    *applied = *value;
    return moved;
}

uint8_t t3_drive_limit(t3_drive *drive, double *v, double *omega)
{
    uint8_t moved = limit_one(v, &drive->v, drive->step_v);
    moved |= limit_one(omega, &drive->omega, drive->step_omega);
    drive->limited += moved;
    return moved;
}

void t3_drive_hard_stop(t3_drive *drive)
{
    drive->v = drive->omega = 0.0;
}
