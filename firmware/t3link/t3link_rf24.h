// t3link_rf24.h: the NRF24L01 settings both ends of the t3mpc_ros link share (RF24
// library, Arduino).  Included by firmware/arduino/t3robot and t3bridge; not part of the
// portable C library (it needs RF24 and C++).  firmware/README.md, "Radio settings".
#ifndef T3LINK_RF24_H
#define T3LINK_RF24_H

#include <RF24.h>

const uint8_t T3_RADIO_CE = 9;
const uint8_t T3_RADIO_CSN = 10;              // SPI: MOSI 11, MISO 12, SCK 13
const uint8_t T3_RADIO_CHANNEL = 76;          // 2476 MHz; the same on both ends
const uint8_t T3_ADDRESS_TO_ROBOT[6] = "T3CMD";
const uint8_t T3_ADDRESS_TO_LAPTOP[6] = "T3TLM";

// Start the radio, sending to `to` and listening on `from`.  Without a radio on the SPI
// bus it never returns: it blinks the LED (a board must not run without its link).
inline void t3_radio_begin(RF24 &radio, const uint8_t *to, const uint8_t *from) {
  if (!radio.begin()) {
    pinMode(LED_BUILTIN, OUTPUT);
    for (;;) {
      digitalWrite(LED_BUILTIN, !digitalRead(LED_BUILTIN));
      delay(100);
    }
  }
  radio.setChannel(T3_RADIO_CHANNEL);
  radio.setDataRate(RF24_1MBPS);
  radio.setPALevel(RF24_PA_LOW);          // raise it once the 3.3 V supply is clean
  radio.enableDynamicPayloads();
  radio.setAutoAck(true);
  radio.setRetries(2, 3);                 // 750 us apart, 3 retries: a stale frame is worthless
  radio.openWritingPipe(to);
  radio.openReadingPipe(1, from);
  radio.startListening();
}

// Read one received payload into buf[32]; 0 if none (or a corrupt length, dropped).
inline uint8_t t3_radio_receive(RF24 &radio, uint8_t *buf) {
  if (!radio.available()) return 0;
  uint8_t n = radio.getDynamicPayloadSize();
  if (n < 1 || n > 32) {
    radio.flush_rx();
    return 0;
  }
  radio.read(buf, n);
  return n;
}

// Send one payload (a frame without its delimiters) and listen again.
inline void t3_radio_send(RF24 &radio, const uint8_t *payload, uint8_t n) {
  radio.stopListening();
  radio.write(payload, n);
  radio.startListening();
}

#endif
