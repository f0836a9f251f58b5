/*
 * Rotations for an 8-bit core, shared by t3_sha256.c and t3_chacha20.c (internal).
 *
 * avr-gcc compiles a 32-bit rotate or shift by n bits as a loop of n single-bit steps
 * (about 7 cycles each), but a rotate by 8, 16 or 24 as byte moves and a rotate or shift by
 * one bit as four or five instructions.  So the ciphers write every rotate as a byte
 * rotation plus a few one-bit steps; T3_OPAQUE keeps avr-gcc from folding consecutive
 * one-bit steps back into a loop.  On a 32- or 64-bit host the compiler turns it all back
 * into rotate instructions.
 */
#ifndef T3_BITS_H
#define T3_BITS_H

#include <stdint.h>

#if defined(__GNUC__)
#define T3_INLINE static inline __attribute__((always_inline))
#else
#define T3_INLINE static inline
#endif
#if defined(__AVR__) && defined(__GNUC__)
#define T3_OPAQUE(x) __asm__("" : "+r"(x))
#else
#define T3_OPAQUE(x) ((void)0)
#endif

T3_INLINE uint32_t t3_rotr8(uint32_t x) { return (x >> 8) | (x << 24); }
T3_INLINE uint32_t t3_rotl8(uint32_t x) { return (x << 8) | (x >> 24); }
T3_INLINE uint32_t t3_rot16(uint32_t x) { return (x >> 16) | (x << 16); }
T3_INLINE uint32_t t3_rotr1(uint32_t x) { T3_OPAQUE(x); return (x >> 1) | (x << 31); }
T3_INLINE uint32_t t3_rotl1(uint32_t x) { T3_OPAQUE(x); return (x << 1) | (x >> 31); }
T3_INLINE uint32_t t3_shr1(uint32_t x) { T3_OPAQUE(x); return x >> 1; }

#endif
