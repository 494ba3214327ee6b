/* AUTOSAR E2E profile 5 for the hrg-hil wire contract: see hrg_e2e_p05.h and docs/firmware.md. */
#include "hrg_e2e_p05.h"

uint16_t hrg_crc16_ccitt(const uint8_t *data, size_t n, uint16_t crc)
{
    for (size_t i = 0; i < n; i++) {
        crc ^= (uint16_t)data[i] << 8;
        for (int b = 0; b < 8; b++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

uint16_t hrg_e2e_p05_crc(const uint8_t *frame, size_t length, size_t offset, uint16_t data_id,
                         const uint32_t *nonce)
{
    const uint8_t id[2] = {(uint8_t)(data_id & 0xFFu), (uint8_t)(data_id >> 8)};
    uint16_t crc = hrg_crc16_ccitt(frame, offset, 0xFFFFu);
    crc = hrg_crc16_ccitt(frame + offset + 2, length - offset - 2, crc);
    crc = hrg_crc16_ccitt(id, 2, crc);
    if (nonce != NULL) {
        const uint8_t run[4] = {(uint8_t)(*nonce & 0xFFu), (uint8_t)((*nonce >> 8) & 0xFFu),
                                (uint8_t)((*nonce >> 16) & 0xFFu), (uint8_t)(*nonce >> 24)};
        crc = hrg_crc16_ccitt(run, 4, crc);
    }
    return crc;
}

void hrg_e2e_p05_protect(uint8_t *frame, size_t length, size_t offset, uint16_t data_id, const uint32_t *nonce,
                         uint8_t *counter)
{
    frame[offset + 2] = *counter;
    uint16_t crc = hrg_e2e_p05_crc(frame, length, offset, data_id, nonce);
    frame[offset] = (uint8_t)(crc & 0xFFu);
    frame[offset + 1] = (uint8_t)(crc >> 8);
    *counter = (uint8_t)(*counter + 1u);
}

void hrg_e2e_p05_rx_init(hrg_e2e_rx *rx, uint8_t max_delta)
{
    rx->counter = 0xFFu;
    rx->max_delta = max_delta;
    rx->has_taken = 0;
    rx->taken = 0;
}

hrg_e2e_status hrg_e2e_p05_check(hrg_e2e_rx *rx, const uint8_t *frame, size_t length, size_t offset,
                                 uint16_t data_id, const uint32_t *nonce)
{
    uint16_t got = (uint16_t)(frame[offset] | (frame[offset + 1] << 8));
    if (got != hrg_e2e_p05_crc(frame, length, offset, data_id, nonce))
        return HRG_E2E_ERROR;
    uint8_t received = frame[offset + 2];
    uint8_t delta = (uint8_t)(received - rx->counter);
    hrg_e2e_status status;
    if (delta > rx->max_delta)
        status = HRG_E2E_WRONG_SEQUENCE;
    else if (delta == 0)
        status = HRG_E2E_REPEATED;
    else if (delta == 1)
        status = HRG_E2E_OK;
    else
        status = HRG_E2E_OK_SOME_LOST;
    rx->counter = received;
    return status;
}

int hrg_e2e_p05_fresh(const hrg_e2e_rx *rx, const uint8_t *frame, size_t offset, hrg_e2e_status status)
{
    if (status == HRG_E2E_ERROR)
        return 0;
    if (rx->has_taken) {
        uint8_t ahead = (uint8_t)(frame[offset + 2] - rx->taken);
        if (ahead == 0)
            return 0;
        if (ahead <= rx->max_delta)
            return 1;
    }
    return status == HRG_E2E_OK || status == HRG_E2E_OK_SOME_LOST;
}

void hrg_e2e_p05_take(hrg_e2e_rx *rx, const uint8_t *frame, size_t offset)
{
    rx->has_taken = 1;
    rx->taken = frame[offset + 2];
}
