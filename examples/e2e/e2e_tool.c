/* Command-line driver of the C reference, for tests/test_e2e.py and for checking a port by hand:
 *   e2e_tool protect OFFSET DATA_ID COUNTER NONCE HEX     -> the protected frame, hex
 *   e2e_tool check MAX_DELTA OFFSET DATA_ID NONCE HEX...  -> per frame: status code, fresh (0/1); a fresh
 *                                                            frame is taken
 * NONCE: the run nonce the CRC is bound to (e.g. 0x1A2B3C4D), or - for plain profile 5 (HRG_STATUS).
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "hrg_e2e_p05.h"

static size_t unhex(const char *s, uint8_t *out)
{
    size_t n = strlen(s) / 2;
    for (size_t i = 0; i < n; i++) {
        unsigned v;
        sscanf(s + 2 * i, "%2x", &v);
        out[i] = (uint8_t)v;
    }
    return n;
}

/* "-": NULL (plain profile 5); else the nonce, in *value */
static const uint32_t *nonce_arg(const char *s, uint32_t *value)
{
    if (strcmp(s, "-") == 0)
        return NULL;
    *value = (uint32_t)strtoul(s, NULL, 0);
    return value;
}

int main(int argc, char **argv)
{
    uint8_t frame[64];
    uint32_t nonce_value;
    if (argc == 7 && strcmp(argv[1], "protect") == 0) {
        size_t offset = strtoul(argv[2], NULL, 0);
        uint16_t id = (uint16_t)strtoul(argv[3], NULL, 0);
        uint8_t counter = (uint8_t)strtoul(argv[4], NULL, 0);
        const uint32_t *nonce = nonce_arg(argv[5], &nonce_value);
        size_t n = unhex(argv[6], frame);
        hrg_e2e_p05_protect(frame, n, offset, id, nonce, &counter);
        for (size_t i = 0; i < n; i++)
            printf("%02x", frame[i]);
        printf("\n");
        return 0;
    }
    if (argc >= 6 && strcmp(argv[1], "check") == 0) {
        hrg_e2e_rx rx;
        hrg_e2e_p05_rx_init(&rx, (uint8_t)strtoul(argv[2], NULL, 0));
        size_t offset = strtoul(argv[3], NULL, 0);
        uint16_t id = (uint16_t)strtoul(argv[4], NULL, 0);
        const uint32_t *nonce = nonce_arg(argv[5], &nonce_value);
        for (int a = 6; a < argc; a++) {
            size_t n = unhex(argv[a], frame);
            hrg_e2e_status st = hrg_e2e_p05_check(&rx, frame, n, offset, id, nonce);
            int fresh = hrg_e2e_p05_fresh(&rx, frame, offset, st);
            if (fresh)
                hrg_e2e_p05_take(&rx, frame, offset);
            printf("%d %d\n", (int)st, fresh);
        }
        return 0;
    }
    fprintf(stderr, "usage: e2e_tool protect OFFSET DATA_ID COUNTER NONCE|- HEX | "
                    "check MAX_DELTA OFFSET DATA_ID NONCE|- HEX...\n");
    return 2;
}
