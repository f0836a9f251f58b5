// t3bridge: the laptop's radio relay for t3mpc_ros: USB serial at 9600 baud <-> NRF24L01.
//
// A byte pump (docs/protocol.md section 2, "Radio payload"): the bytes between two 0x00
// delimiters from the laptop go out as one radio payload; a received payload is written to
// the laptop as 0x00, payload, 0x00.  It never alters a frame (CRC and MACs are end to
// end) and holds no key.  A candidate longer than a radio payload is dropped.
// Wiring and radio settings: firmware/README.md (the same as the robot's, with the two
// addresses swapped).

#include <RF24.h>
#include <SPI.h>

#include <t3link_rf24.h>   // pins and radio settings, shared with the robot

const uint8_t PAYLOAD_MAX = 32;

RF24 radio(T3_RADIO_CE, T3_RADIO_CSN);
uint8_t frame[PAYLOAD_MAX];
uint8_t length = 0;
bool overlong = false;

void setup() {
  Serial.begin(9600);
  t3_radio_begin(radio, T3_ADDRESS_TO_ROBOT, T3_ADDRESS_TO_LAPTOP);
}

void loop() {
  // Laptop -> robot: one delimited frame, one payload.
  while (Serial.available() > 0) {
    uint8_t byte = (uint8_t)Serial.read();
    if (byte != 0) {
      if (length < PAYLOAD_MAX) frame[length++] = byte;
      else overlong = true;
      continue;
    }
    if (length > 0 && !overlong) t3_radio_send(radio, frame, length);
    length = 0;
    overlong = false;
  }
  // Robot -> laptop.
  uint8_t payload[PAYLOAD_MAX], n;
  while ((n = t3_radio_receive(radio, payload)) > 0) {
    Serial.write((uint8_t)0);
    Serial.write(payload, n);
    Serial.write((uint8_t)0);
  }
}
