"""
The controller's hard-case and QP report: status values and warnings of the MPC step (ROS-free).

:class:`ControllerReport` is a base of :class:`t3mpc_ros.nodes.controller.ControllerNode`:
it keeps the robot step's hard-case flags (standstill with a lateral offset, manoeuvres,
unreachable goals, infeasible references) and the paper mode's softened outputs between two
statuses, and turns them into status values and WARN messages.  It uses the node's ``mpc``,
``throttled`` (a :class:`t3mpc_ros.nodes.common.LogThrottle`) and the state the node's
constructor sets (``hard_case``, ``reported``, ``reported_softened``, ``residual_max``,
``residual_window``, ``last_unreachable``).
"""

LOG_THROTTLE_SEC = 5.0   # [s] between repeated warnings of one hard case in the log


class ControllerReport:
    """Hard-case and QP facts of the controller's status (a base class of ControllerNode)."""

    def _note_hard_cases(self, result):
        """Keep the robot step's hard-case flags for the status; warn in the log (throttled)."""
        if result.unreachable_goal:
            self.last_unreachable = float(result.goal_heading_deg)
        self.hard_case = {'standstill': bool(result.standstill_condition),
                          'manoeuvre': bool(result.manoeuvre),
                          'infeasible': bool(result.infeasible_reference),
                          'residual': float(result.infeasibility)}
        if result.infeasible_reference:
            self.residual_max = max(self.residual_max, float(result.infeasibility))
            self.residual_window = max(self.residual_window, float(result.infeasibility))
        # One key per case: a frequent case must not silence another.  The texts are built
        # only when due (these run at every step of a hard case).
        log = self.throttled
        if result.unreachable_goal:
            if log.due('unreachable', LOG_THROTTLE_SEC):
                log.logger.warning(self._unreachable_text(result.goal_heading_deg))
        elif result.standstill_condition and not result.manoeuvre:
            if log.due('standstill', LOG_THROTTLE_SEC):
                log.logger.warning(self._standstill_text())
        elif result.manoeuvre:
            if log.due('manoeuvre', LOG_THROTTLE_SEC):
                log.logger.warning(self._manoeuvre_text())
        if result.infeasible_reference and log.due('infeasible', LOG_THROTTLE_SEC):
            log.logger.warning(self._infeasible_text(float(result.infeasibility)))

    def _standstill_text(self):
        return ('standstill with a lateral offset (Brockett): at rest off the goal and no '
                'more manoeuvres (robot_mpc.standstill_max_attempts = {} per standstill); '
                'the robot stays at rest'.format(self.mpc.settings.standstill_max_attempts))

    def _unreachable_text(self, heading_deg):
        return ('standstill goal refused: its heading {:.1f} deg is beyond robot_mpc.'
                'theta_max_deg = {:g} deg, so no manoeuvre can end there; the robot does '
                'not drive'.format(heading_deg, self.mpc.settings.theta_max_deg))

    def _manoeuvre_text(self):
        return ('standstill with a lateral offset (Brockett): manoeuvre running ({} started '
                'in this run, at most {} per standstill)'.format(
                    self.mpc.counters.manoeuvres, self.mpc.settings.standstill_max_attempts))

    def _infeasible_text(self, residual):
        return ('reference not kinematically feasible: residual {:.3g} m/s > '
                'robot_mpc.infeasible_tolerance = {:.3g} m/s; tracking its feasible '
                'part'.format(residual, self.mpc.settings.infeasible_tolerance))

    def _robot_report(self, values):
        """
        Add the robot hard cases to the status values; return the WARN messages.

        A case counts if it holds at the last step or held at any step since the previous
        status (from the core counters' increase), so that a short one is not missed by a
        1 Hz status.  A detection that starts no manoeuvre is one after the manoeuvres gave
        up (each manoeuvre start is also a detection).
        """
        counters = self.mpc.counters
        case = self.hard_case
        new = {key: getattr(counters, key) - count for key, count in self.reported.items()}
        gave_up = case['standstill'] and not case['manoeuvre']
        values.update({
            'standstill_detected': counters.standstill, 'manoeuvres': counters.manoeuvres,
            'manoeuvre_active': case['manoeuvre'], 'standstill_gave_up': gave_up,
            'unreachable_goal': counters.unreachable_goal,
            'infeasible_reference_steps': counters.infeasible_reference,
            'infeasible_reference': case['infeasible'],
            'infeasible_residual_last': case['residual'],
            'infeasible_residual_max': self.residual_max,
            'clipped_commands': counters.clipped, 'max_clip': counters.max_clip})
        messages = []
        if self.last_unreachable is not None:
            messages.append(self._unreachable_text(self.last_unreachable))
            self.last_unreachable = None
        elif gave_up or new['standstill'] > new['manoeuvres']:
            messages.append(self._standstill_text())
        elif case['manoeuvre'] or new['manoeuvres']:
            messages.append(self._manoeuvre_text())
        if new['infeasible_reference']:
            messages.append('{} ({} step(s) since the last status)'.format(
                self._infeasible_text(self.residual_window), new['infeasible_reference']))
        self.reported = {key: getattr(counters, key) for key in self.reported}
        self.residual_window = 0.0
        return messages

    def _paper_report(self, values):
        """
        Add the paper-mode QP facts to the status values; return the WARN messages.

        ``output_softened``: steps whose plan exceeds the soft output bounds (y could not
        be kept inside with the input bounds); ``max_clip``: the largest change the bounds
        made to the QP's own first move (solver tolerance when all is well).
        """
        counters = self.mpc.counters
        values.update({'output_softened': counters.softened, 'max_clip': counters.max_clip})
        new = counters.softened - self.reported_softened
        self.reported_softened = counters.softened
        if new:
            self.throttled.log(
                'softened', 5.0, 'warning',
                'output bounds exceeded by the plan in {} step(s): the input bounds cannot '
                'keep y inside them'.format(new))
            return ['output bounds softened in {} step(s) since the last status'.format(new)]
        return []
