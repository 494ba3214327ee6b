"""Worst-case CAN / CAN FD frame lengths and bus load of dbc/hrg.dbc."""

from pathlib import Path

import cantools
import pytest

from hrg_wire.busload import bus_load_report, format_report, frame_bits, frame_time_s

DBC = Path(__file__).parents[1] / "dbc" / "hrg.dbc"
NOMINAL = 1_000_000
DATA = 5_000_000


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(DBC)


def test_classic_8_byte_standard_is_135_bits():
    # g = 34, s = 8: 34 + 64 + 13 + floor((34 + 64 - 1) / 4) = 111 + 24 = 135
    assert frame_bits(8, fd=False) == (135, 0)
    # 0 bytes: 34 + 13 + floor(33/4) = 47 + 8 = 55
    assert frame_bits(0, fd=False) == (55, 0)
    # extended, 8 bytes: 54 + 64 + 13 + floor(117/4) = 131 + 29 = 160
    assert frame_bits(8, fd=False, extended_id=True) == (160, 0)
    assert frame_time_s(8, 500_000, 0, fd=False) == pytest.approx(135 / 500_000)


def test_fd_16_bytes_brs():
    # arbitration: SOF 1 + ID 11 + RRS + IDE + FDF + res + BRS = 17,
    #   stuff floor(16/4) = 4 -> 21; trailer CRCdel+ACK+ACKdel+EOF7+IFS3 = 13
    #   nominal = 21 + 13 = 34
    # stuffed region n = 17 + ESI 1 + DLC 4 + 128 = 150 -> floor(149/4) = 37,
    #   37 - 4 = 33 in the data phase
    # data = 1 + 4 + 128 + 33 + stuff count 4 + CRC17 + fixed 6 = 193
    assert frame_bits(16) == (34, 193)
    # 34 us + 193 / 5 = 38.6 us -> 72.6 us
    assert frame_time_s(16, NOMINAL, DATA) == pytest.approx(72.6e-6)


def test_fd_24_bytes_brs():
    # nominal 34 as above
    # n = 17 + 5 + 192 = 214 -> floor(213/4) = 53, 53 - 4 = 49 in the data phase
    # data = 5 + 192 + 49 + 4 + CRC21 + fixed 7 = 278
    assert frame_bits(24) == (34, 278)
    # 34 us + 278 / 5 = 55.6 us -> 89.6 us
    assert frame_time_s(24, NOMINAL, DATA) == pytest.approx(89.6e-6)


def test_fd_20_and_48_bytes_brs():
    # 20: n = 182 -> 45 stuff, 41 in data; data = 5 + 160 + 41 + 4 + 21 + 7 = 238
    assert frame_bits(20) == (34, 238)
    # 48: n = 406 -> 101 stuff, 97 in data; data = 5 + 384 + 97 + 4 + 21 + 7 = 518
    assert frame_bits(48) == (34, 518)
    assert frame_time_s(20, NOMINAL, DATA) == pytest.approx(81.6e-6)
    assert frame_time_s(48, NOMINAL, DATA) == pytest.approx(137.6e-6)


def test_fd_crc_switch_between_16_and_20_bytes():
    # 16 -> 20 bytes: +32 data bits, +8 stuff bits, CRC 17 -> 21 (+4), fixed 6 -> 7 (+1)
    assert frame_bits(20)[1] - frame_bits(16)[1] == 32 + 8 + 4 + 1


def test_fd_without_brs_and_extended_id():
    # no BRS: everything at the nominal rate, same total
    assert frame_bits(16, brs=False) == (34 + 193, 0)
    assert frame_time_s(16, NOMINAL, DATA, brs=False) == pytest.approx(227e-6)
    # extended: n_arb = 1+11+1+1+18+1+1+1+1 = 36, stuff floor(35/4) = 8 -> 44 + 13 = 57
    # n = 36 + 5 + 64 = 105 -> floor(104/4) = 26, 18 in data; data = 69 + 18 + 27 = 114
    assert frame_bits(8, extended_id=True) == (57, 114)


@pytest.mark.parametrize("bad", [9, 10, 13, 17, 25, 33, 63, 65, -1])
def test_invalid_fd_length_raises(bad):
    with pytest.raises(ValueError, match="CAN FD payload length"):
        frame_bits(bad)


def test_invalid_classic_length_raises():
    with pytest.raises(ValueError, match="classical CAN"):
        frame_bits(12, fd=False)


def test_report_hrg_dbc(db):
    rep = bus_load_report(db)  # rates from the DBC attributes
    assert rep["nominal_bitrate"] == NOMINAL
    assert rep["data_bitrate"] == DATA
    assert rep == bus_load_report(db, NOMINAL, DATA)
    rows = {r["name"]: r for r in rep["messages"]}
    assert set(rows) == {"HRG_PICKOFF", "HRG_FORCER", "HRG_STATUS", "HRG_CTRL_TELEMETRY"}
    expected_cycle = {
        "HRG_PICKOFF": 500,
        "HRG_FORCER": 500,
        "HRG_STATUS": 100_000,
        "HRG_CTRL_TELEMETRY": 10_000,
    }
    for name, r in rows.items():
        assert r["fd"] is True
        assert r["cycle_us"] == expected_cycle[name]
        t = frame_time_s(r["length"], NOMINAL, DATA)
        assert r["frame_us"] == pytest.approx(t * 1e6)
        assert r["load"] == pytest.approx(t / (r["cycle_us"] * 1e-6))
    # hand values (E2E-protected layout: pickoff 24 B, forcer, status and telemetry 48 B):
    # 89.6/500 + 137.6/500 + 137.6/100000 + 137.6/10000; 32 B: n = 17 + 5 + 256 = 278 -> floor(277/4) = 69
    # stuff bits, 65 in the data phase; data = 5 + 256 + 65 + 4 + CRC21 + 7 = 358 -> 34 + 358/5 = 105.6 us;
    # 48 B: n = 17 + 5 + 384 = 406 -> 101 stuff bits, 97 in the data phase; data = 5 + 384 + 97 + 4 + 21 + 7
    # = 518 -> 34 + 518/5 = 137.6 us
    assert frame_bits(32) == (34, 358)
    assert frame_bits(48) == (34, 518)
    assert rows["HRG_PICKOFF"]["load"] == pytest.approx(0.1792)
    assert rows["HRG_FORCER"]["load"] == pytest.approx(0.2752)
    assert rep["total_load"] == pytest.approx(0.469536)
    assert rep["total_load"] == pytest.approx(sum(r["load"] for r in rep["messages"]))
    assert rep["total_load"] <= 0.50
    text = format_report(rep)
    assert "HRG_FORCER" in text and "total" in text and "46.954" in text


def test_report_4khz_exceeds_half(db):
    rep = bus_load_report(db, cycle_us={"HRG_PICKOFF": 250, "HRG_FORCER": 250})
    rows = {r["name"]: r for r in rep["messages"]}
    assert rows["HRG_PICKOFF"]["cycle_us"] == 250
    assert rows["HRG_STATUS"]["cycle_us"] == 100_000
    assert rep["total_load"] == pytest.approx(0.3584 + 0.5504 + 0.001376 + 0.01376)
    assert rep["total_load"] > 0.5


def test_report_fallbacks_and_errors():
    # ms fallback, message without cycle time, missing bit-rate attributes
    src = """VERSION ""
NS_ :
BS_:
BU_: A
BO_ 1 CYC: 8 A
 SG_ X : 0|8@1+ (1,0) [0|255] "" A
BO_ 2 NOCYC: 8 A
 SG_ Y : 0|8@1+ (1,0) [0|255] "" A
BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 1 10;
"""
    db = cantools.database.load_string(src, database_format="dbc")
    with pytest.raises(ValueError, match="Baudrate"):
        bus_load_report(db)
    with pytest.raises(ValueError, match="BaudrateCANFD"):
        bus_load_report(db, nominal_bitrate=500_000)
    rep = bus_load_report(db, 500_000, 2_000_000)
    rows = {r["name"]: r for r in rep["messages"]}
    assert rows["CYC"]["cycle_us"] == 10_000
    assert rows["CYC"]["fd"] is False
    assert rows["CYC"]["bits_nominal"] == 135 and rows["CYC"]["bits_data"] == 0
    assert rows["CYC"]["load"] == pytest.approx(270e-6 / 10e-3)
    assert rows["NOCYC"]["cycle_us"] is None and rows["NOCYC"]["load"] == 0
    assert rep["total_load"] == pytest.approx(0.027)
    with pytest.raises(ValueError, match="unknown"):
        bus_load_report(db, 500_000, 2_000_000, cycle_us={"NOPE": 100})
