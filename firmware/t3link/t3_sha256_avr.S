/*
 * The SHA-256 compression (FIPS 180-4 section 6.2.2) in AVR assembly, for t3_sha256.c.
 *
 *   void t3_sha256_compress_avr(uint32_t h[8], const uint8_t block[64]);
 *
 * Written for t3link from the standard; the portable C compression in t3_sha256.c is the
 * reference it is tested against (tools/firmware.py's golden vectors run both: the host
 * build has only the C one, the AVR build selects this file unless T3_SHA256_PORTABLE is
 * defined).  What makes it about 1.6 times faster than avr-gcc's code of the C one:
 *
 * - Rotations.  A 32-bit rotation by 8k bits is free: the bytes are only renamed.  So each
 *   rotation is a byte renaming and a few one-bit steps (lsl/rol/rol/rol/adc, 5 cycles, or
 *   bst/lsr/ror/ror/ror/bld, 6), and the three rotations of each big Sigma are nested
 *   so that the steps add up (x ^ rotr_a(x ^ rotr_b(x)) ...): Sigma0 takes six left steps,
 *   Sigma1 seven.  avr-gcc keeps every value in the same byte order and moves bytes instead.
 * - Registers.  In a round, a and e and b ^ c (for Maj) stay in registers from the round
 *   before: a and b alternate between two register sets (T1 is summed into the set that
 *   held b, which becomes the next a), so only d, f, g and h are read from RAM.
 * - Memory.  The eight working variables stay in place in RAM (slot k holds variable
 *   (k + t) mod 8 in round t), the rounds are unrolled in groups of eight so that every
 *   slot is a constant displacement from Y.  The schedule is computed 16 words at a time
 *   between groups of 16 rounds into a 32-word buffer: each new W[t] is written over
 *   W[t-16] and 16 words further, so W[t-15], W[t-7] and W[t-2] are always at fixed
 *   positive displacements from the pointer, with no wrap and no copying.
 *
 * Cycles per compression on the ATmega328P (simavr, tools/firmware.py cycles): about 20,700
 * (the C code: 32,000).  RAM: 161 bytes of .bss (state, group counter, schedule); stack:
 * the 20 registers pushed (T3_SHA256_AVR_STACK in tools/firmware.py).
 */
#if defined(__AVR__) && !defined(T3_SHA256_PORTABLE)

/* The round registers.  P and Q: a and b (their roles swap each round); E: e; M: b ^ c,
 * then Maj, then T2; S: a ^ b for the next round's M; U: a Sigma or Ch. */
#define A0 r2
#define A1 r3
#define A2 r4
#define A3 r5
#define B0 r6
#define B1 r7
#define B2 r8
#define B3 r9
#define E0 r10
#define E1 r11
#define E2 r12
#define E3 r13
#define M0 r14
#define M1 r15
#define M2 r16
#define M3 r17
#define S0 r18
#define S1 r19
#define S2 r20
#define S3 r21
#define U0 r22
#define U1 r23
#define U2 r24
#define U3 r25
#define ZERO r1
#define XL r26
#define XH r27
#define YL r28
#define YH r29
#define ZL r30
#define ZH r31

/* Bytes past the eight words of the state: the groups left to run. */
#define GROUPS 32

/* Rotate the 32-bit x3:x2:x1:x0 left by one bit (5 cycles). */
.macro ROTL1 x0, x1, x2, x3
    lsl \x0
    rol \x1
    rol \x2
    rol \x3
    adc \x0, ZERO
.endm

/* Rotate right by one bit (6 cycles). */
.macro ROTR1 x0, x1, x2, x3
    bst \x0, 0
    lsr \x3
    ror \x2
    ror \x1
    ror \x0
    bld \x3, 7
.endm

/* Byte i of Ch(e, f, g) = g ^ (e & (f ^ g)) into u, for round n (g in r0). */
.macro CH_BYTE n, i, u, e
    ldd \u, Y + 4 * ((5 - \n) & 7) + \i
    ldd r0, Y + 4 * ((6 - \n) & 7) + \i
    eor \u, r0
    and \u, \e
    eor \u, r0
.endm

/*
 * Round n of a group of eight: p = a, q = b on entry; q = the new a on exit.  Variable v
 * (a = 0 ... h = 7) is in slot (v - n) mod 8.  Renaming: R(u, k) is the word whose byte i
 * is u's byte (i + k) mod 4, that is rotr(8k)(u); the comments track which R of a register
 * set a value is.
 */
.macro ROUND n, p0, p1, p2, p3, q0, q1, q2, q3
    /* Maj(a, b, c) = b ^ ((a ^ b) & (b ^ c)), with b ^ c in M from the round before. */
    movw S0, \p0
    movw S2, \p2
    eor S0, \q0
    eor S1, \q1
    eor S2, \q2
    eor S3, \q3                 /* S = a ^ b */
    and M0, S0
    and M1, S1
    and M2, S2
    and M3, S3
    eor M0, \q0
    eor M1, \q1
    eor M2, \q2
    eor M3, \q3                 /* M = Maj */
    /* Sigma0(a) = rotr2 ^ rotr13 ^ rotr22 = rotr22(a ^ rotr23(a ^ rotr21(a))). */
    movw U0, \p0
    movw U2, \p2
    ROTL1 U0, U1, U2, U3
    ROTL1 U0, U1, U2, U3
    ROTL1 U0, U1, U2, U3        /* rotr21(a) = R(rotl3(a), 3) = R(U, 3) */
    eor U0, \p1
    eor U1, \p2
    eor U2, \p3
    eor U3, \p0                 /* t = a ^ rotr21(a) = R(U, 3) */
    ROTL1 U0, U1, U2, U3        /* rotr23(t) = R(rotl1(t), 3) = R(U, 2) */
    eor U0, \p2
    eor U1, \p3
    eor U2, \p0
    eor U3, \p1                 /* t = a ^ rotr23(t) = R(U, 2) */
    ROTL1 U0, U1, U2, U3
    ROTL1 U0, U1, U2, U3        /* rotr22(t) = R(rotl2(t), 3) = R(U, 1) */
    add M0, U1
    adc M1, U2
    adc M2, U3
    adc M3, U0                  /* M = T2 = Sigma0(a) + Maj */
    /* T1 = h + K[t] + W[t] + Ch(e, f, g) + Sigma1(e), into q (b is used up). */
    ldd \q0, Y + 4 * ((7 - \n) & 7) + 0
    ldd \q1, Y + 4 * ((7 - \n) & 7) + 1
    ldd \q2, Y + 4 * ((7 - \n) & 7) + 2
    ldd \q3, Y + 4 * ((7 - \n) & 7) + 3
    lpm r0, Z+                  /* lpm and ld leave the carry alone */
    add \q0, r0
    lpm r0, Z+
    adc \q1, r0
    lpm r0, Z+
    adc \q2, r0
    lpm r0, Z+
    adc \q3, r0
    ld r0, X+
    add \q0, r0
    ld r0, X+
    adc \q1, r0
    ld r0, X+
    adc \q2, r0
    ld r0, X+
    adc \q3, r0
    /* Ch(e, f, g), a byte at a time. */
    CH_BYTE \n, 0, U0, E0
    CH_BYTE \n, 1, U1, E1
    CH_BYTE \n, 2, U2, E2
    CH_BYTE \n, 3, U3, E3
    add \q0, U0
    adc \q1, U1
    adc \q2, U2
    adc \q3, U3
    /* Sigma1(e) = rotr6 ^ rotr11 ^ rotr25 = rotr6(e ^ rotr5(e ^ rotr14(e))). */
    movw U0, E0
    movw U2, E2
    ROTL1 U0, U1, U2, U3
    ROTL1 U0, U1, U2, U3        /* rotr14(e) = R(rotl2(e), 2) = R(U, 2) */
    eor U0, E2
    eor U1, E3
    eor U2, E0
    eor U3, E1                  /* t = e ^ rotr14(e) = R(U, 2) */
    ROTL1 U0, U1, U2, U3
    ROTL1 U0, U1, U2, U3
    ROTL1 U0, U1, U2, U3        /* rotr5(t) = R(rotl3(t), 1) = R(U, 3) */
    eor U0, E1
    eor U1, E2
    eor U2, E3
    eor U3, E0                  /* t = e ^ rotr5(t) = R(U, 3) */
    ROTL1 U0, U1, U2, U3
    ROTL1 U0, U1, U2, U3        /* rotr6(t) = R(rotl2(t), 1) = R(U, 0) = U */
    add \q0, U0
    adc \q1, U1
    adc \q2, U2
    adc \q3, U3                 /* q = T1 */
    /* The new e = d + T1, in E and in d's slot (the old e is in its own slot). */
    ldd E0, Y + 4 * ((3 - \n) & 7) + 0
    add E0, \q0
    ldd E1, Y + 4 * ((3 - \n) & 7) + 1
    adc E1, \q1
    ldd E2, Y + 4 * ((3 - \n) & 7) + 2
    adc E2, \q2
    ldd E3, Y + 4 * ((3 - \n) & 7) + 3
    adc E3, \q3
    std Y + 4 * ((3 - \n) & 7) + 0, E0
    std Y + 4 * ((3 - \n) & 7) + 1, E1
    std Y + 4 * ((3 - \n) & 7) + 2, E2
    std Y + 4 * ((3 - \n) & 7) + 3, E3
    /* The new a = T1 + T2, in q and in h's slot. */
    add \q0, M0
    adc \q1, M1
    adc \q2, M2
    adc \q3, M3
    std Y + 4 * ((7 - \n) & 7) + 0, \q0
    std Y + 4 * ((7 - \n) & 7) + 1, \q1
    std Y + 4 * ((7 - \n) & 7) + 2, \q2
    std Y + 4 * ((7 - \n) & 7) + 3, \q3
    movw M0, S0
    movw M2, S2                 /* the next round's b ^ c */
.endm

/* P, Q, E and M for the round that starts a group (slot 0 holds a). */
.macro LOAD_ROUND_REGISTERS
    ldd A0, Y + 0
    ldd A1, Y + 1
    ldd A2, Y + 2
    ldd A3, Y + 3
    ldd B0, Y + 4
    ldd B1, Y + 5
    ldd B2, Y + 6
    ldd B3, Y + 7
    ldd E0, Y + 16
    ldd E1, Y + 17
    ldd E2, Y + 18
    ldd E3, Y + 19
    ldd M0, Y + 8
    ldd M1, Y + 9
    ldd M2, Y + 10
    ldd M3, Y + 11
    eor M0, B0
    eor M1, B1
    eor M2, B2
    eor M3, B3
.endm

    .section .bss.t3_sha256_avr, "aw", @nobits
t3_sha256_avr_state:
    .skip 8 * 4 + 1
t3_sha256_avr_schedule:
    .skip 32 * 4

    .section .progmem.data.t3_sha256_avr_k, "a", @progbits
/* FIPS 180-4 section 4.2.2, as little-endian words (lpm reads the low byte first). */
t3_sha256_avr_k:
    .long 0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1
    .long 0x923f82a4, 0xab1c5ed5, 0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3
    .long 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174, 0xe49b69c1, 0xefbe4786
    .long 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da
    .long 0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147
    .long 0x06ca6351, 0x14292967, 0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13
    .long 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85, 0xa2bfe8a1, 0xa81a664b
    .long 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070
    .long 0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a
    .long 0x5b9cca4f, 0x682e6ff3, 0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208
    .long 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2

    .section .text.t3_sha256_compress_avr, "ax", @progbits
    .global t3_sha256_compress_avr
    .type t3_sha256_compress_avr, @function
/* r25:r24 = h (eight little-endian words), r23:r22 = block (64 bytes, big-endian words). */
t3_sha256_compress_avr:
    push r2
    push r3
    push r4
    push r5
    push r6
    push r7
    push r8
    push r9
    push r10
    push r11
    push r12
    push r13
    push r14
    push r15
    push r16
    push r17
    push YL
    push YH
    push r24
    push r25
    /* The working variables a..h = h[0..7], in slots 0..7. */
    ldi YL, lo8(t3_sha256_avr_state)
    ldi YH, hi8(t3_sha256_avr_state)
    movw XL, r24
    ldi r18, 32
1:  ld r0, X+
    st Y+, r0
    dec r18
    brne 1b
    /* W[0..15]: the block's big-endian words as little-endian ones. */
    movw ZL, r22
    ldi XL, lo8(t3_sha256_avr_schedule)
    ldi XH, hi8(t3_sha256_avr_schedule)
    ldi r18, 16
2:  ld r22, Z+
    ld r21, Z+
    ld r20, Z+
    ld r19, Z+
    st X+, r19
    st X+, r20
    st X+, r21
    st X+, r22
    dec r18
    brne 2b
    ldi r18, 8
    sts t3_sha256_avr_state + GROUPS, r18
    ldi YL, lo8(t3_sha256_avr_state)
    ldi YH, hi8(t3_sha256_avr_state)
    ldi XL, lo8(t3_sha256_avr_schedule)
    ldi XH, hi8(t3_sha256_avr_schedule)
    ldi ZL, lo8(t3_sha256_avr_k)
    ldi ZH, hi8(t3_sha256_avr_k)
    LOAD_ROUND_REGISTERS
.Lgroup:
    ROUND 0, A0, A1, A2, A3, B0, B1, B2, B3
    ROUND 1, B0, B1, B2, B3, A0, A1, A2, A3
    ROUND 2, A0, A1, A2, A3, B0, B1, B2, B3
    ROUND 3, B0, B1, B2, B3, A0, A1, A2, A3
    ROUND 4, A0, A1, A2, A3, B0, B1, B2, B3
    ROUND 5, B0, B1, B2, B3, A0, A1, A2, A3
    ROUND 6, A0, A1, A2, A3, B0, B1, B2, B3
    ROUND 7, B0, B1, B2, B3, A0, A1, A2, A3
    ldd r0, Y + GROUPS
    dec r0
    std Y + GROUPS, r0
    brne 3f
    rjmp .Lfinish
3:  sbrc r0, 0
    rjmp .Lgroup                /* an odd count left: the second group of 16 rounds */
    /*
     * The next 16 words of the schedule, W[t] for t = 16c .. 16c + 15, written over W[t-16]
     * (X) and 16 words above it (Y + 60).  Y walks W[t-16] and is then at W[t-15]; W[t-7]
     * and W[t-2] are at Y + 32 and Y + 52 (the upper half for the words this pass wrote).
     * A: the sum; S, U, M (here V): temporaries.
     */
    ldi YL, lo8(t3_sha256_avr_schedule)
    ldi YH, hi8(t3_sha256_avr_schedule)
    movw XL, YL
4:  ld A0, Y+
    ld A1, Y+
    ld A2, Y+
    ld A3, Y+                   /* W[t-16] */
    ldd r0, Y + 32
    add A0, r0
    ldd r0, Y + 33
    adc A1, r0
    ldd r0, Y + 34
    adc A2, r0
    ldd r0, Y + 35
    adc A3, r0                  /* + W[t-7] */
    /* sigma0(x) = rotr7 ^ rotr18 ^ shr3, x = W[t-15]; shr3 is rotr3 with its top 3 bits
     * cleared. */
    ldd S0, Y + 0
    ldd S1, Y + 1
    ldd S2, Y + 2
    ldd S3, Y + 3
    movw M0, S0
    movw M2, S2
    ROTL1 M0, M1, M2, M3        /* rotr7(x) = R(rotl1(x), 1) = R(M, 1) */
    ROTR1 S0, S1, S2, S3
    ROTR1 S0, S1, S2, S3        /* rotr18(x) = R(rotr2(x), 2) = R(S, 2) */
    eor M0, S1
    eor M1, S2
    eor M2, S3
    eor M3, S0                  /* R(M, 1) = rotr7 ^ rotr18 */
    ROTR1 S0, S1, S2, S3
    andi S3, 0x1f               /* S = shr3(x) */
    eor M0, S3
    eor M1, S0
    eor M2, S1
    eor M3, S2                  /* R(M, 1) = sigma0(x) */
    add A0, M1
    adc A1, M2
    adc A2, M3
    adc A3, M0
    /* sigma1(y) = rotr17 ^ rotr19 ^ shr10, y = W[t-2]; shr10 = R(rotr2(y), 1) with its top
     * 10 bits cleared. */
    ldd S0, Y + 52
    ldd S1, Y + 53
    ldd S2, Y + 54
    ldd S3, Y + 55
    ROTR1 S0, S1, S2, S3
    movw U0, S0
    movw U2, S2                 /* U = rotr1(y) */
    ROTR1 S0, S1, S2, S3
    movw M0, S0
    movw M2, S2                 /* M = rotr2(y) */
    ROTR1 S0, S1, S2, S3        /* S = rotr3(y) */
    eor U0, S0
    eor U1, S1
    eor U2, S2
    eor U3, S3                  /* rotr17 ^ rotr19 = R(U, 2) */
    eor U2, M1
    eor U3, M2
    andi M3, 0x3f
    eor U0, M3                  /* R(U, 2) = sigma1(y) */
    add A0, U2
    adc A1, U3
    adc A2, U0
    adc A3, U1
    st X+, A0
    st X+, A1
    st X+, A2
    st X+, A3
    std Y + 60, A0
    std Y + 61, A1
    std Y + 62, A2
    std Y + 63, A3
    cpi YL, lo8(t3_sha256_avr_schedule + 64)
    breq 5f
    rjmp 4b
5:  ldi YL, lo8(t3_sha256_avr_state)
    ldi YH, hi8(t3_sha256_avr_state)
    ldi XL, lo8(t3_sha256_avr_schedule)
    ldi XH, hi8(t3_sha256_avr_schedule)
    LOAD_ROUND_REGISTERS
    rjmp .Lgroup
.Lfinish:
    /* h[i] += the working variables. */
    pop ZH
    pop ZL
    ldi r18, 8
6:  ld r19, Y+
    ld r20, Y+
    ld r21, Y+
    ld r22, Y+
    ldd r23, Z + 0
    add r19, r23
    ldd r23, Z + 1
    adc r20, r23
    ldd r23, Z + 2
    adc r21, r23
    ldd r23, Z + 3
    adc r22, r23
    st Z+, r19
    st Z+, r20
    st Z+, r21
    st Z+, r22
    dec r18
    brne 6b
    pop YH
    pop YL
    pop r17
    pop r16
    pop r15
    pop r14
    pop r13
    pop r12
    pop r11
    pop r10
    pop r9
    pop r8
    pop r7
    pop r6
    pop r5
    pop r4
    pop r3
    pop r2
    ret
    .size t3_sha256_compress_avr, . - t3_sha256_compress_avr

#endif
