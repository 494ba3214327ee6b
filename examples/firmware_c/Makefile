# hrg_firmware: a C99 controller firmware for the hrg-hil emulator on SocketCAN (see README.md).
#
#   make                          # -> ../../out/firmware_c/hrg_firmware (out/ is git-ignored)
#   make BUILD=/tmp/fw            # build somewhere else (the tests do)
#   make -C examples/firmware_c   # from the repository root
#
# Everything the firmware knows about the frames comes from the DBC at build time, nothing generated is
# committed:
#   $(BUILD)/hrg.{h,c}         cantools generate_c_source --use-round (ids, lengths, pack/unpack, scales)
#   $(BUILD)/hrg_dbc_attrs.h   the DBC attributes cantools' C generator does not emit: E2EDataID,
#                              E2EMaxDeltaCounter, the byte offset of the E2E header, GenMsgCycleTimeUs,
#                              and each signal's declared [min|max] (the encoders saturate to it)
# Needs: a C99 compiler (cc), make, and a python with cantools (python -m cantools).

HERE := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))

CC ?= cc
PYTHON ?= python3
DBC ?= $(HERE)/../../dbc/hrg.dbc
E2E ?= $(HERE)/../e2e
BUILD ?= $(HERE)/../../out/firmware_c
CFLAGS ?= -std=c99 -Wall -Wextra -Werror -O2
LDLIBS ?= -lm

# The generated frame code: --use-round rounds physical values to raw (as the project's python encoder
# does; cantools' default truncates towards zero, a bias of up to 1 LSB).
GEN_FLAGS = --use-round --database-name hrg

.PHONY: all clean
all: $(BUILD)/hrg_firmware

$(BUILD):
	mkdir -p $@

$(BUILD)/hrg.h: $(DBC) | $(BUILD)
	$(PYTHON) -m cantools generate_c_source $(GEN_FLAGS) -o $(BUILD) $(DBC)

$(BUILD)/hrg.c: $(BUILD)/hrg.h

# The per-message attributes, read from the DBC (defaults from its BA_DEF_DEF_), and the checks that the
# E2E header is what hrg_e2e_p05.c handles: profile P05, byte aligned, E2eCounter right after E2eCrc.
define HRG_ATTRS_PY
import sys, cantools
db = cantools.database.load_file(sys.argv[1])
defs = {k: d.default_value for k, d in db.dbc.attribute_definitions.items()}
out = ["/* Generated from the DBC by examples/firmware_c/Makefile: do not edit, do not commit. */",
       "#ifndef HRG_DBC_ATTRS_H", "#define HRG_DBC_ATTRS_H"]
for m in db.messages:
    a = dict(defs, **{k: v.value for k, v in m.dbc.attributes.items()})
    crc, cnt = m.get_signal_by_name("E2eCrc"), m.get_signal_by_name("E2eCounter")
    if a.get("E2EProfile") != "P05":
        sys.exit("%s: E2EProfile %r, only P05 is supported" % (m.name, a.get("E2EProfile")))
    if (crc.byte_order, cnt.byte_order) != ("little_endian",) * 2 or crc.start % 8 or crc.length != 16 \
            or cnt.start != crc.start + 16 or cnt.length != 8:
        sys.exit("%s: the E2E header is not a byte-aligned little-endian E2eCrc + E2eCounter" % m.name)
    n = "HRG_ATTR_" + m.name.upper()
    out += ["#define %s_E2E_DATA_ID (0x%04Xu)" % (n, a["E2EDataID"]),
            "#define %s_E2E_MAX_DELTA (%du)" % (n, a["E2EMaxDeltaCounter"]),
            "#define %s_E2E_OFFSET (%du)" % (n, crc.start // 8),
            "#define %s_CYCLE_TIME_US (%du)" % (n, a.get("GenMsgCycleTimeUs") or 1000 * (a.get("GenMsgCycleTime") or 0))]
    for s in m.signals:
        if s.minimum is not None and s.maximum is not None:
            out += ["#define %s_%s_MIN (%r)" % (n, s.name.upper(), float(s.minimum)),
                    "#define %s_%s_MAX (%r)" % (n, s.name.upper(), float(s.maximum))]
out.append("#endif")
open(sys.argv[2], "w").write("\n".join(out) + "\n")
endef
export HRG_ATTRS_PY

$(BUILD)/hrg_dbc_attrs.h: $(DBC) | $(BUILD)
	$(PYTHON) -c "$$HRG_ATTRS_PY" $(DBC) $@

OBJS = $(BUILD)/hrg_firmware.o $(BUILD)/hrg.o $(BUILD)/hrg_e2e_p05.o

$(BUILD)/hrg_firmware.o: $(HERE)/hrg_firmware.c $(HERE)/hrg_control.h $(BUILD)/hrg.h $(BUILD)/hrg_dbc_attrs.h \
		$(E2E)/hrg_e2e_p05.h
	$(CC) $(CFLAGS) -I$(BUILD) -I$(E2E) -I$(HERE) -c $< -o $@

$(BUILD)/hrg.o: $(BUILD)/hrg.c $(BUILD)/hrg.h
	$(CC) $(CFLAGS) -I$(BUILD) -c $< -o $@

$(BUILD)/hrg_e2e_p05.o: $(E2E)/hrg_e2e_p05.c $(E2E)/hrg_e2e_p05.h | $(BUILD)
	$(CC) $(CFLAGS) -I$(E2E) -c $< -o $@

$(BUILD)/hrg_firmware: $(OBJS)
	$(CC) $(CFLAGS) $(LDFLAGS) $(OBJS) -o $@ $(LDLIBS)

clean:
	rm -rf $(BUILD)
