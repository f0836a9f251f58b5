// t3robot: the robot's firmware for t3mpc_ros on an Arduino Uno / Nano (ATmega328P).
//
// An NRF24L01 on the RF24 library carries the radio link (protocol v3, docs/protocol.md,
// implemented by the t3link library); a dual H-bridge (L298N or TB6612FNG) drives two DC
// motors with quadrature encoders; wheel odometry gives the pose the robot reports.
// Wiring, pins, radio settings, keys and flashing: firmware/README.md.
//
// Every 20 ms tick: the link's command (after its watchdog and fail-safe), clamped to the
// robot's speed limits and then to its acceleration limits (t3_drive.h), becomes wheel
// speed set-points, a PI loop per wheel turns them into PWM, the encoder counts of the
// tick update the odometry, and the link's next frame (telemetry, or the block's SEAL)
// goes out over the radio.  Between ticks the received payloads are fed to the link.
//
// The loop is t3_robot.h's, the same the simulated chip runs (firmware/avr/robot_main.c):
// the tick first, then at most 4 payloads per pass and none within 3 ms of the tick, so no
// flood delays a tick by more than 2 ms (firmware/README.md, "Cycles on the chip"); the
// fail-safe drops the set-points at once.  Fail safe at boot and on failure: the motor pins
// low before anything else (and a watchdog reset ends in the same setup), the hardware
// watchdog (120 ms, reset every tick), an init that fails stops with the motors off and
// blinks the LED 3 times, a pause, again (no radio: t3_radio_begin blinks fast), a boot counter in
// two EEPROM slots (t3_bootcount.h) and epoch entropy from the watchdog timer's jitter.

#include <RF24.h>
#include <SPI.h>
#include <avr/pgmspace.h>
#include <avr/wdt.h>

#include <t3_robot.h>
#include <t3link.h>
#include <t3link_rf24.h>

#include "link_key.h"   // T3_LINK_KEY[] (flash): made by `python3 tools/firmware.py key-header`

// ---- pins (firmware/README.md, "Wiring") -----------------------------------------------
const uint8_t PIN_ENC_LEFT_A = 2;       // INT0
const uint8_t PIN_ENC_RIGHT_A = 3;      // INT1
const uint8_t PIN_ENC_LEFT_B = A1;
const uint8_t PIN_ENC_RIGHT_B = A2;
const uint8_t PIN_LEFT_PWM = 5;         // ENA (L298N) / PWMA (TB6612FNG)
const uint8_t PIN_LEFT_IN1 = 7;
const uint8_t PIN_LEFT_IN2 = 8;
const uint8_t PIN_RIGHT_PWM = 6;        // ENB / PWMB
const uint8_t PIN_RIGHT_IN1 = 4;
const uint8_t PIN_RIGHT_IN2 = A3;

// ---- the robot (measure yours) -----------------------------------------------------------
const float WHEEL_RADIUS = 0.033f;      // m
const float TRACK_WIDTH = 0.160f;       // m, between the wheel contact points
const float TICKS_PER_REV = 1320.0f;    // encoder edges counted per wheel revolution
const float V_MAX = 1.0f;               // m/s, the robot's own limit on top of the laptop's
const float OMEGA_MAX = 3.0f;           // rad/s
// The drive's acceleration limits: the scenario's robot_mpc.a_max and alpha_max (the
// laptop's controller plans within them, but a command that comes late over the radio
// would otherwise be a jump of two of its steps); 0 = no limit.
const float A_MAX = 1.0f;               // m/s^2
const float ALPHA_MAX = 5.0f;           // rad/s^2
// A stop (STOP, the watchdog) ramps down at A_MAX / ALPHA_MAX; true: the set-points drop
// to zero at once (the PI loops then cut the PWM).  The fail-safe always drops at once.
const bool HARD_STOP = false;
const float WHEEL_V_FULL = 1.2f;        // m/s of a wheel at PWM 255 (feed-forward)
const float KP = 120.0f, KI = 600.0f;   // PWM per m/s of wheel speed error, and per m

const uint16_t TICK_MS = 20;
const uint16_t ROBOT_ID = 0;            // 0 for a lone robot; 1..N in a fleet (robot keys)
const uint16_t EEPROM_BOOT_COUNT = 8;   // 14 bytes: the two slots of the boot counter
const uint8_t BLINKS_INIT_FAILED = 3;

RF24 radio(T3_RADIO_CE, T3_RADIO_CSN);   // radio pins and settings: t3link_rf24.h
t3_robot robot;

volatile long ticks_left = 0, ticks_right = 0;
float x = 0.0f, y = 0.0f, theta = 0.0f;
float integral_left = 0.0f, integral_right = 0.0f;

// A watchdog reset leaves the watchdog running at its shortest period: stop it before
// setup (avr-libc's recipe), so that a reset always ends in setup with the motors off.
void early_wdt_off(void) __attribute__((naked, used, section(".init3")));
void early_wdt_off(void) {
  MCUSR = 0;
  wdt_disable();
}

void on_left_edge() { ticks_left += digitalRead(PIN_ENC_LEFT_B) ? -1 : 1; }
void on_right_edge() { ticks_right += digitalRead(PIN_ENC_RIGHT_B) ? 1 : -1; }

void motor(uint8_t pwm_pin, uint8_t in1, uint8_t in2, float duty) {
  int pwm = (int)constrain(duty, -255.0f, 255.0f);
  digitalWrite(in1, pwm > 0 ? HIGH : LOW);
  digitalWrite(in2, pwm < 0 ? HIGH : LOW);
  analogWrite(pwm_pin, abs(pwm));
}

void motors_off() {
  const uint8_t motor_pins[] = {PIN_LEFT_PWM, PIN_LEFT_IN1, PIN_LEFT_IN2,
                                PIN_RIGHT_PWM, PIN_RIGHT_IN1, PIN_RIGHT_IN2};
  for (uint8_t pin : motor_pins) {
    digitalWrite(pin, LOW);
    pinMode(pin, OUTPUT);
  }
}

// PI wheel speed control with feed-forward; the integral is cleared when standing.
float wheel(float target, float measured, float &integral, float dt) {
  if (target == 0.0f) {
    integral = 0.0f;
    return 0.0f;
  }
  float error = target - measured;
  integral = constrain(integral + error * dt, -0.3f, 0.3f);
  return 255.0f * target / WHEEL_V_FULL + KP * error + KI * integral;
}

// Stop here for good: motors off, the LED blinking `blinks` times, a pause, again.
void halt(uint8_t blinks) {
  motors_off();
  wdt_disable();
  pinMode(LED_BUILTIN, OUTPUT);
  for (;;) {
    for (uint8_t i = 0; i < blinks; ++i) {
      digitalWrite(LED_BUILTIN, HIGH);
      delay(150);
      digitalWrite(LED_BUILTIN, LOW);
      delay(150);
    }
    delay(1000);
  }
}

// ---- the transport: one radio payload is one frame without its delimiters -------------
uint8_t radio_receive(void *, uint8_t *buf) { return t3_radio_receive(radio, buf); }
void radio_send(void *, const uint8_t *frame, uint8_t n) {
  t3_radio_send(radio, frame + 1, (uint8_t)(n - 2));   // the frame without its delimiters
}
uint32_t clock_ms(void *) { return millis(); }

// ---- one tick: the applied speeds to the wheels, the odometry to the link ---------------
void tick(void *, uint8_t, double v, double omega, t3_pose *pose) {
  const float dt = TICK_MS * 0.001f;
  wdt_reset();   // the tick ran: the watchdog's 120 ms start again
  // Odometry from this tick's encoder counts (midpoint heading).
  noInterrupts();
  long left = ticks_left, right = ticks_right;
  ticks_left = ticks_right = 0;
  interrupts();
  const float metres_per_tick = 2.0f * PI * WHEEL_RADIUS / TICKS_PER_REV;
  float d_left = left * metres_per_tick, d_right = right * metres_per_tick;
  float d = 0.5f * (d_left + d_right), d_theta = (d_right - d_left) / TRACK_WIDTH;
  x += d * cos(theta + 0.5f * d_theta);
  y += d * sin(theta + 0.5f * d_theta);
  theta += d_theta;

  // Wheel speeds of the unicycle command: v -+ omega b / 2.
  float target_left = v - 0.5f * omega * TRACK_WIDTH;
  float target_right = v + 0.5f * omega * TRACK_WIDTH;
  motor(PIN_LEFT_PWM, PIN_LEFT_IN1, PIN_LEFT_IN2,
        wheel(target_left, d_left / dt, integral_left, dt));
  motor(PIN_RIGHT_PWM, PIN_RIGHT_IN1, PIN_RIGHT_IN2,
        wheel(target_right, d_right / dt, integral_right, dt));

  // The tick's frame: the measured speeds, as the laptop's estimator expects.
  t3_pose_from_si(pose, x, y, theta, d / dt, d_theta / dt);
}

void setup() {
  motors_off();                          // before anything else, after any reset
  pinMode(PIN_ENC_LEFT_B, INPUT_PULLUP);
  pinMode(PIN_ENC_RIGHT_B, INPUT_PULLUP);
  pinMode(PIN_ENC_LEFT_A, INPUT_PULLUP);
  pinMode(PIN_ENC_RIGHT_A, INPUT_PULLUP);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_LEFT_A), on_left_edge, RISING);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_RIGHT_A), on_right_edge, RISING);
  t3_radio_begin(radio, T3_ADDRESS_TO_LAPTOP, T3_ADDRESS_TO_ROBOT);

  // Epochs: 8 bytes of watchdog-jitter entropy and the boot counter, then the link; the
  // key comes out of flash into a buffer that is wiped (no raw key in RAM after init).
  uint8_t key[sizeof T3_LINK_KEY], entropy[T3_ENTROPY];
  t3_eeprom eeprom;
  noInterrupts();
  t3_robot_entropy(entropy);
  interrupts();
  t3_robot_avr_eeprom(&eeprom, EEPROM_BOOT_COUNT);
  memcpy_P(key, T3_LINK_KEY, sizeof key);
  int init = t3_robot_start(&robot, key, sizeof key, ROBOT_ID, &eeprom, entropy,
                            T3_COMMAND_TIMEOUT_MS);
  t3_wipe(key, sizeof key);
  t3_wipe(entropy, sizeof entropy);
  if (init != 0) halt(BLINKS_INIT_FAILED);

  const t3_transport transport = {radio_receive, radio_send, NULL, 1, clock_ms};
  t3_robot_init(&robot, &transport, tick, NULL, V_MAX, OMEGA_MAX, A_MAX, ALPHA_MAX, HARD_STOP,
                TICK_MS);
  wdt_enable(WDTO_120MS);
}

void loop() { t3_robot_poll(&robot); }
