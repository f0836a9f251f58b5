/* t3_robot: the robot's bounded main loop (t3_robot.h). */
#include "t3_robot.h"

void t3_robot_init(t3_robot *robot, const t3_transport *transport, t3_tick_fn tick_fn,
                   void *tick_ctx, double v_max, double omega_max, double a_max,
                   double alpha_max, uint8_t hard_stop, uint16_t tick_ms)
{
    robot->transport = *transport;
    robot->tick_fn = tick_fn;
    robot->tick_ctx = tick_ctx;
    robot->v_max = v_max;
    robot->omega_max = omega_max;
    robot->hard_stop = hard_stop;
    robot->tick_ms = tick_ms;
    robot->next_tick_ms = transport->now_ms(transport->ctx) + tick_ms;
    robot->ticks = robot->late_ticks = robot->units = robot->capped = robot->guarded = 0;
    t3_drive_init(&robot->drive, a_max, alpha_max, tick_ms * 0.001);
}

static double clamp(double value, double limit)
{
    return value > limit ? limit : (value < -limit ? -limit : value);
}

void t3_robot_tick(t3_robot *robot, uint32_t now_ms)
{
    int16_t v_code, omega_code;
    double v, omega;
    t3_pose pose;
    uint8_t frame[T3_WIRE_MAX];
    size_t n;
    uint8_t driving = t3_link_drive(&robot->link, now_ms, &v_code, &omega_code);
    v = clamp(v_code * 0.001, robot->v_max);
    omega = clamp(omega_code * 0.001, robot->omega_max);
    if (!driving && (robot->hard_stop || robot->link.failsafe)) t3_drive_hard_stop(&robot->drive);
    t3_drive_limit(&robot->drive, &v, &omega);
    robot->tick_fn(robot->tick_ctx, driving, v, omega, &pose);
    n = t3_link_next_frame(&robot->link, &pose, frame);
    robot->transport.send(robot->transport.ctx, frame, (uint8_t)n);
    robot->ticks++;
}

uint8_t t3_robot_poll(t3_robot *robot)
{
    uint8_t unit[T3_ROBOT_UNIT], n, i, k, ticked = 0;
    t3_command cmd;
    const t3_transport *io = &robot->transport;
    uint32_t now_ms = io->now_ms(io->ctx);
    /* The tick first: it runs as soon as the loop comes round, whatever is waiting. */
    if ((int32_t)(now_ms - robot->next_tick_ms) >= 0) {
        t3_robot_tick(robot, now_ms);
        ticked = 1;
        robot->next_tick_ms += robot->tick_ms;
        /* A whole tick behind (a stall): start the schedule again rather than run a burst. */
        if ((int32_t)(now_ms - robot->next_tick_ms) >= 0) {
            robot->late_ticks++;
            robot->next_tick_ms = now_ms + robot->tick_ms;
        }
    }
    for (k = 0; k < T3_ROBOT_RX_CAP; ++k) {
        if (k > 0 || ticked) now_ms = io->now_ms(io->ctx);
        if ((int32_t)(robot->next_tick_ms - now_ms) <= T3_ROBOT_GUARD_MS) {
            robot->guarded++;
            return ticked;
        }
        n = io->receive(io->ctx, unit);
        if (n == 0) break;
        if (n > T3_ROBOT_UNIT) n = T3_ROBOT_UNIT;
        robot->units++;
        /* One payload is one frame without its delimiters (docs/protocol.md section 2). */
        if (io->framed) t3_link_feed(&robot->link, 0, now_ms, &cmd);
        for (i = 0; i < n; ++i) t3_link_feed(&robot->link, unit[i], now_ms, &cmd);
        if (io->framed) t3_link_feed(&robot->link, 0, now_ms, &cmd);
    }
    if (k == T3_ROBOT_RX_CAP) robot->capped++;
    return ticked;
}
