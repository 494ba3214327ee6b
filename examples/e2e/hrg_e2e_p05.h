/* AUTOSAR E2E profile 5 for the hrg-hil wire contract (dbc/hrg.dbc, contract version 2): a reference in C99,
 * no dependencies.
 *
 * Every message of the contract carries, at a byte offset given by the position of its E2eCrc signal in
 * the DBC (0 in dbc/hrg.dbc), a 3-byte header: the CRC (2 bytes, little endian) and then an 8-bit
 * counter.  The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR) over the
 * frame's bytes before the header, then the bytes after the CRC (the counter included) to the end of the
 * frame, then the message's E2EDataID (a DBC attribute, never sent) low byte, then high byte, and then, for
 * a run-bound message (every message but HRG_STATUS), the run nonce's four bytes, least significant first
 * (HRG_STATUS announces the nonce in its signal RunNonce and is plain profile 5).
 * Every function that computes the CRC takes `nonce`: a pointer to the run nonce, or NULL for plain
 * profile 5.
 * The normative text, test vectors and the receiver's rules are in docs/firmware.md; this code is checked
 * against the Python implementation (hrg_wire/e2e.py) by tests/test_e2e.py.
 */
#ifndef HRG_E2E_P05_H
#define HRG_E2E_P05_H

#include <stddef.h>
#include <stdint.h>

typedef enum {
    HRG_E2E_OK = 0x00,            /* counter +1 */
    HRG_E2E_NO_NEW_DATA = 0x01,   /* no frame when one was due (reported by the caller) */
    HRG_E2E_ERROR = 0x07,         /* CRC wrong: the frame is garbage (or of another message or run) */
    HRG_E2E_REPEATED = 0x08,      /* counter unchanged */
    HRG_E2E_OK_SOME_LOST = 0x20,  /* counter +2 .. +max_delta */
    HRG_E2E_WRONG_SEQUENCE = 0x40 /* counter jumped further (or went back) */
} hrg_e2e_status;

typedef struct {
    uint8_t counter;    /* counter of the last frame whose CRC was right; init 0xFF */
    uint8_t max_delta;  /* the message's E2EMaxDeltaCounter */
    int has_taken;      /* a frame was taken as new data */
    uint8_t taken;      /* counter of the last frame taken as new data */
} hrg_e2e_rx;

/* CRC-16/CCITT-FALSE, continued from crc (0xFFFF to start) */
uint16_t hrg_crc16_ccitt(const uint8_t *data, size_t n, uint16_t crc);

/* The profile-5 CRC of a frame of `length` bytes whose header starts at byte `offset`, continued over the
 * run nonce *nonce (NULL: plain profile 5). */
uint16_t hrg_e2e_p05_crc(const uint8_t *frame, size_t length, size_t offset, uint16_t data_id,
                         const uint32_t *nonce);

/* Sender: write *counter and the CRC into the header, then advance *counter (255 wraps to 0).
 * Call once per frame sent: every frame, a re-sent one included, carries the next counter. */
void hrg_e2e_p05_protect(uint8_t *frame, size_t length, size_t offset, uint16_t data_id, const uint32_t *nonce,
                         uint8_t *counter);

/* Receiver: the state before the first frame. */
void hrg_e2e_p05_rx_init(hrg_e2e_rx *rx, uint8_t max_delta);

/* Receiver: E2E_P05Check of one frame (the caller has checked id and length). */
hrg_e2e_status hrg_e2e_p05_check(hrg_e2e_rx *rx, const uint8_t *frame, size_t length, size_t offset,
                                 uint16_t data_id, const uint32_t *nonce);

/* Receiver: whether a checked frame may be used as new data (docs/firmware.md, "Taking a frame"). */
int hrg_e2e_p05_fresh(const hrg_e2e_rx *rx, const uint8_t *frame, size_t offset, hrg_e2e_status status);

/* Receiver: record that the frame was used as new data. */
void hrg_e2e_p05_take(hrg_e2e_rx *rx, const uint8_t *frame, size_t offset);

#endif
