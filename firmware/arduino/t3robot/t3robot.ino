// t3robot: the robot's firmware for t3mpc_ros on an Arduino Uno / Nano (ATmega328P).
//
// An NRF24L01 on the RF24 library carries the radio link (protocol v2, docs/protocol.md,
// implemented by the t3link library); a dual H-bridge (L298N or TB6612FNG) drives two DC
// motors with quadrature encoders; wheel odometry gives the pose the robot reports.
// Wiring, pins, radio settings, keys and flashing: firmware/README.md.
//
// Every 20 ms tick: the link's command (after its watchdog and fail-safe), clamped to the
// robot's speed limits and then to its acceleration limits (t3_drive.h), becomes wheel
// speed set-points, a PI loop per wheel turns them into PWM, the encoder counts of the
// tick update the odometry, and the link's next frame (telemetry, or the block's SEAL)
// goes out over the radio.  Between ticks every received payload is fed to the link.

#include <EEPROM.h>
#include <RF24.h>
#include <SPI.h>

#include <t3link.h>
#include <t3link_rf24.h>

#include "link_key.h"   // T3_LINK_KEY[]: made by `python3 tools/firmware.py key-header`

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
// A stop (STOP, the watchdog, the fail-safe) ramps down at A_MAX / ALPHA_MAX; true: the
// set-points drop to zero at once (the PI loops then cut the PWM).
const bool HARD_STOP = false;
const float WHEEL_V_FULL = 1.2f;        // m/s of a wheel at PWM 255 (feed-forward)
const float KP = 120.0f, KI = 600.0f;   // PWM per m/s of wheel speed error, and per m

const uint32_t TICK_MS = 20;
const int EEPROM_BOOT_COUNT = 0;                  // 4 bytes: the epoch's boot counter

RF24 radio(T3_RADIO_CE, T3_RADIO_CSN);   // radio pins and settings: t3link_rf24.h
t3_link link_state;
t3_drive drive;

volatile long ticks_left = 0, ticks_right = 0;
float x = 0.0f, y = 0.0f, theta = 0.0f;
float integral_left = 0.0f, integral_right = 0.0f;
uint32_t next_tick_ms;

void on_left_edge() { ticks_left += digitalRead(PIN_ENC_LEFT_B) ? -1 : 1; }
void on_right_edge() { ticks_right += digitalRead(PIN_ENC_RIGHT_B) ? 1 : -1; }

// docs/protocol.md 7.2: a new epoch per boot that never repeats for the key: the boot
// counter in EEPROM is incremented and written before its epoch is used.
uint32_t boot_epoch(void *) {
  uint32_t boots;
  EEPROM.get(EEPROM_BOOT_COUNT, boots);
  boots += 1;
  EEPROM.put(EEPROM_BOOT_COUNT, boots);
  return t3_epoch_from_boot_count(&link_state.key, boots);
}

void motor(uint8_t pwm_pin, uint8_t in1, uint8_t in2, float duty) {
  int pwm = (int)constrain(duty, -255.0f, 255.0f);
  digitalWrite(in1, pwm > 0 ? HIGH : LOW);
  digitalWrite(in2, pwm < 0 ? HIGH : LOW);
  analogWrite(pwm_pin, abs(pwm));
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

void setup() {
  pinMode(PIN_ENC_LEFT_B, INPUT_PULLUP);
  pinMode(PIN_ENC_RIGHT_B, INPUT_PULLUP);
  pinMode(PIN_ENC_LEFT_A, INPUT_PULLUP);
  pinMode(PIN_ENC_RIGHT_A, INPUT_PULLUP);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_LEFT_A), on_left_edge, RISING);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_RIGHT_A), on_right_edge, RISING);
  uint8_t motor_pins[] = {PIN_LEFT_PWM, PIN_LEFT_IN1, PIN_LEFT_IN2,
                          PIN_RIGHT_PWM, PIN_RIGHT_IN1, PIN_RIGHT_IN2};
  for (uint8_t pin : motor_pins) {
    pinMode(pin, OUTPUT);
    digitalWrite(pin, LOW);
  }
  t3_radio_begin(radio, T3_ADDRESS_TO_LAPTOP, T3_ADDRESS_TO_ROBOT);
  t3_link_init(&link_state, T3_LINK_KEY, sizeof T3_LINK_KEY, 1, boot_epoch, NULL,
               T3_COMMAND_TIMEOUT_MS);
  t3_drive_init(&drive, A_MAX, ALPHA_MAX, TICK_MS * 0.001);
  next_tick_ms = millis() + TICK_MS;
}

void receive(uint32_t now_ms) {
  uint8_t payload[32], n;
  while ((n = t3_radio_receive(radio, payload)) > 0) {
    // One payload is one frame without its delimiters (docs/protocol.md section 2).
    t3_command command;
    t3_link_feed(&link_state, 0, now_ms, &command);
    for (uint8_t i = 0; i < n; ++i) t3_link_feed(&link_state, payload[i], now_ms, &command);
    t3_link_feed(&link_state, 0, now_ms, &command);
  }
}

void loop() {
  uint32_t now_ms = millis();
  receive(now_ms);
  if ((int32_t)(now_ms - next_tick_ms) < 0) return;
  next_tick_ms += TICK_MS;
  const float dt = TICK_MS * 0.001f;

  // The command to apply (zero after STOP, the watchdog's timeout or the fail-safe).
  int16_t v_code, omega_code;
  uint8_t driving = t3_link_drive(&link_state, now_ms, &v_code, &omega_code);
  double v = constrain(v_code * 0.001f, -V_MAX, V_MAX);
  double omega = constrain(omega_code * 0.001f, -OMEGA_MAX, OMEGA_MAX);
  if (!driving && HARD_STOP) t3_drive_hard_stop(&drive);
  t3_drive_limit(&drive, &v, &omega);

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
  t3_pose pose;
  t3_pose_from_si(&pose, x, y, theta, d / dt, d_theta / dt);
  uint8_t frame[T3_WIRE_MAX];
  size_t n = t3_link_next_frame(&link_state, &pose, frame);
  t3_radio_send(radio, frame + 1, (uint8_t)(n - 2));   // the frame without its delimiters
}
