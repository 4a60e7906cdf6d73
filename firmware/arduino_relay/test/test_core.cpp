// Host tests of the relay core: the shared vectors (test/vectors.txt, which the Python side checks too), then the
// behaviour that needs time: the host-silence watchdog, reply timeouts, feedback frames, garbage on the wire.
//     build/relay_core_test firmware/arduino_relay/test/vectors.txt
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include "relay_core.h"

using namespace relay;
using Bytes = std::vector<uint8_t>;

static int passed = 0, failed = 0;

#define CHECK(cond, ...)                                   \
  do {                                                     \
    if (cond) {                                            \
      ++passed;                                            \
    } else {                                               \
      ++failed;                                            \
      fprintf(stderr, "FAIL %s:%d: ", __FILE__, __LINE__); \
      fprintf(stderr, __VA_ARGS__);                        \
      fprintf(stderr, "\n");                               \
    }                                                      \
  } while (0)

static Bytes unhex(const std::string& text) {
  Bytes out;
  if (text == "-") return out;
  for (size_t i = 0; i + 1 < text.size(); i += 2) out.push_back(static_cast<uint8_t>(strtoul(text.substr(i, 2).c_str(), nullptr, 16)));
  return out;
}

static std::string hex(const uint8_t* data, size_t n) {
  if (!n) return "-";
  std::string out;
  char two[3];
  for (size_t i = 0; i < n; ++i) {
    snprintf(two, sizeof two, "%02x", data[i]);
    out += two;
  }
  return out;
}


static float f32(const std::string& text) {
  Bytes b = unhex(text);
  float value;
  memcpy(&value, b.data(), 4);
  return value;
}

static std::string f32hex(float value) {
  uint8_t b[4];
  memcpy(b, &value, 4);
  return hex(b, 4);
}

struct Collect : FrameSink {
  std::vector<Frame> frames;
  void on_frame(const Frame& frame) override { frames.push_back(frame); }
};

static std::vector<Frame> frames_of(const uint8_t* data, size_t n) {
  FrameParser parser;
  Collect sink;
  for (size_t i = 0; i < n; ++i) parser.push(data[i], sink);
  return sink.frames;
}

static std::vector<Frame> drain_host(RelayCore& core) {
  std::vector<Frame> out = frames_of(core.to_host, core.to_host_len);
  core.to_host_len = 0;
  return out;
}

static std::string drain_board(RelayCore& core, uint8_t board) {
  std::string out(reinterpret_cast<char*>(core.to_board[board]), core.to_board_len[board]);
  core.to_board_len[board] = 0;
  return out;
}

static void run_vectors(const char* path) {
  std::ifstream file(path);
  CHECK(file.good(), "cannot read %s", path);
  std::string line;
  RelayCore* core = nullptr;
  int count = 0;
  while (std::getline(file, line)) {
    if (line.empty() || line[0] == '#') continue;
    std::istringstream in(line);
    std::string kind;
    in >> kind;
    ++count;
    if (kind == "crc") {
      std::string data, crc;
      in >> data >> crc;
      Bytes b = unhex(data);
      CHECK(crc16(b.data(), b.size()) == strtoul(crc.c_str(), nullptr, 16), "crc of %s", data.c_str());
    } else if (kind == "frame") {
      unsigned seq, type;
      std::string payload, frame;
      in >> seq >> type >> payload >> frame;
      Bytes p = unhex(payload);
      uint8_t out[MAX_FRAME];
      size_t n = encode_frame(static_cast<uint8_t>(seq), static_cast<uint8_t>(type), p.data(),
                              static_cast<uint8_t>(p.size()), out);
      CHECK(hex(out, n) == frame, "frame %u/%u: got %s want %s", seq, type, hex(out, n).c_str(), frame.c_str());
      std::vector<Frame> back = frames_of(out, n);
      CHECK(back.size() == 1 && back[0].seq == seq && back[0].type == type && hex(back[0].payload, back[0].len) == payload,
            "frame %u/%u does not decode to itself", seq, type);
    } else if (kind == "pline") {
      unsigned motor;
      std::string pos, vel, want;
      in >> motor >> pos >> vel >> want;
      char out[64];
      size_t n = setpoint_line(static_cast<uint8_t>(motor), f32(pos), f32(vel), out);
      std::string got = hex(reinterpret_cast<uint8_t*>(out), n);
      CHECK(got == want, "p line for %s %s: got '%.*s'", pos.c_str(), vel.c_str(), static_cast<int>(n), out);
    } else if (kind == "tline" || kind == "hline") {
      unsigned motor;
      std::string value, want;
      in >> motor >> value >> want;
      char out[64];
      size_t n = kind == "tline" ? torque_line(static_cast<uint8_t>(motor), f32(value), out)
                                 : hold_line(static_cast<uint8_t>(motor), f32(value), out);
      std::string got = hex(reinterpret_cast<uint8_t*>(out), n);
      CHECK(got == want, "%s for %s: got '%.*s'", kind.c_str(), value.c_str(), static_cast<int>(n), out);
    } else if (kind == "fline" || kind == "fbad") {
      std::string text, pos, vel;
      in >> text;
      Bytes b = unhex(text);
      float p = 0, v = 0;
      bool ok = parse_feedback_line(reinterpret_cast<const char*>(b.data()), b.size(), &p, &v);
      if (kind == "fbad") {
        CHECK(!ok, "reply %s should be refused", text.c_str());
      } else {
        in >> pos >> vel;
        CHECK(ok && f32hex(p) == pos && f32hex(v) == vel, "reply %s: ok=%d %s %s", text.c_str(), ok,
              f32hex(p).c_str(), f32hex(v).c_str());
      }
    } else if (kind == "stream") {
      std::string data, listed;
      unsigned crc_errors;
      in >> data >> crc_errors >> listed;
      Bytes b = unhex(data);
      FrameParser parser;
      Collect sink;
      for (uint8_t byte : b) parser.push(byte, sink);
      std::string got;
      for (const Frame& f : sink.frames) {
        if (!got.empty()) got += ",";
        got += std::to_string(f.seq) + ":" + std::to_string(f.type) + ":" + hex(f.payload, f.len);
      }
      if (got.empty()) got = "-";
      CHECK(got == listed && parser.crc_errors == crc_errors, "stream %s: got %s (%u CRC errors)", data.c_str(),
            got.c_str(), parser.crc_errors);
    } else if (kind == "reset") {
      delete core;
      core = new RelayCore(BOARDS);
    } else if (kind == "route") {
      std::string frame;
      in >> frame;
      Bytes b = unhex(frame);
      core->from_host(b.data(), b.size(), 0);
      for (uint8_t board = 0; board < BOARDS; ++board) {
        std::string want;
        in >> want;
        std::string got = hex(core->to_board[board], core->to_board_len[board]);
        CHECK(got == want, "route %s board %u: got %s want %s", frame.substr(0, 12).c_str(), board, got.c_str(),
              want.c_str());
        core->to_board_len[board] = 0;
      }
      core->to_host_len = 0;
    } else {
      CHECK(false, "unknown vector kind %s", kind.c_str());
    }
  }
  delete core;
  CHECK(count > 40, "only %d vectors in %s", count, path);
}

static Bytes frame(uint8_t seq, uint8_t type, const Bytes& payload) {
  uint8_t out[MAX_FRAME];
  size_t n = encode_frame(seq, type, payload.data(), static_cast<uint8_t>(payload.size()), out);
  return Bytes(out, out + n);
}

static Bytes setpoints(uint16_t mask, float pos, float vel) {
  Bytes p = {static_cast<uint8_t>(mask & 0xFF), static_cast<uint8_t>(mask >> 8)};
  for (uint8_t s = 0; s < SLOTS; ++s) {
    if (!((mask >> s) & 1)) continue;
    float pair[2] = {pos + s, vel};
    const uint8_t* raw = reinterpret_cast<const uint8_t*>(pair);
    p.insert(p.end(), raw, raw + 8);
  }
  return p;
}

static void send(RelayCore& core, const Bytes& bytes, uint32_t now) { core.from_host(bytes.data(), bytes.size(), now); }

static void test_watchdog(uint32_t start) {
  RelayCore core;
  send(core, frame(0, CONFIG, {200, 0}), start);
  send(core, frame(1, ARM, {0xFF, 0x01}), start);
  core.poll(start);
  CHECK(core.armed_mask == 0x1FF, "armed mask 0x%x", core.armed_mask);
  for (uint8_t b = 0; b < BOARDS; ++b) drain_board(core, b);
  drain_host(core);
  core.poll(start + 150);
  CHECK(!core.tripped, "tripped after 150 ms of a 200 ms watchdog (start %u)", start);
  send(core, frame(2, HEARTBEAT, {}), start + 150);  // a heartbeat feeds it
  core.poll(start + 300);
  CHECK(!core.tripped, "a host heartbeat did not feed the watchdog (start %u)", start);
  core.poll(start + 351);
  CHECK(core.tripped && core.armed_mask == 0, "no trip after 201 ms of silence (start %u)", start);
  for (uint8_t b = 0; b < BOARDS; ++b) {
    std::string lines = drain_board(core, b);
    CHECK(lines == "w axis0.requested_state 1\nw axis1.requested_state 1\n", "board %u got '%s'", b, lines.c_str());
  }
  std::vector<Frame> out = drain_host(core);
  bool said = false;
  for (const Frame& f : out) said |= f.type == ERROR && f.payload[0] == WATCHDOG;
  CHECK(said, "the watchdog error frame was not sent");
  core.poll(start + 2000);
  for (uint8_t b = 0; b < BOARDS; ++b) CHECK(drain_board(core, b).empty(), "the watchdog idled board %u twice", b);
  send(core, frame(3, ARM, {0x01, 0x00}), start + 2000);
  CHECK(!core.tripped && core.armed_mask == 1, "ARM after a trip did not re-arm");
}

static Bytes values(uint16_t mask, float value) {
  Bytes p = {static_cast<uint8_t>(mask & 0xFF), static_cast<uint8_t>(mask >> 8)};
  for (uint8_t s = 0; s < SLOTS; ++s) {
    if (!((mask >> s) & 1)) continue;
    const uint8_t* raw = reinterpret_cast<const uint8_t*>(&value);
    p.insert(p.end(), raw, raw + 4);
  }
  return p;
}

static bool acked(const std::vector<Frame>& frames, uint8_t seq, uint8_t type) {
  for (const Frame& f : frames)
    if (f.type == ACK && f.len == 2 && f.payload[0] == seq && f.payload[1] == type) return true;
  return false;
}

// Torque mode: `c` lines, then setpoints that only poll; the watchdog idles the pulling motors, and the ARM after
// it puts them in position control without torque feed-forward before closed loop, never back to pulling.
static void test_torque_mode_and_the_watchdog() {
  RelayCore core;
  send(core, frame(0, CONFIG, {200, 0}), 0);
  send(core, frame(1, ARM, {0xFF, 0x01}), 0);
  for (uint8_t b = 0; b < BOARDS; ++b) drain_board(core, b);
  drain_host(core);
  send(core, frame(2, TORQUE, values(0x1FF, -0.2f)), 10);
  CHECK(acked(drain_host(core), 2, TORQUE), "TORQUE was not acknowledged");
  CHECK(core.torque_mask == 0x1FF, "torque mask 0x%x", core.torque_mask);
  CHECK(drain_board(core, 0) == "c 0 -0.2000\nc 1 -0.2000\n", "board 0 was not put in torque mode");
  for (uint8_t b = 1; b < BOARDS; ++b) drain_board(core, b);
  send(core, frame(3, SETPOINT, setpoints(0x1FF, 10.0f, 0.5f)), 20);
  for (uint8_t b = 0; b < BOARDS; ++b) {
    std::string lines = drain_board(core, b);
    CHECK(lines == "f 0\n", "board %u in torque mode got '%s' (a `p` line would end torque mode)", b, lines.c_str());
    const char* reply = "1.500000 0.000000\r\n";
    core.from_board(b, reinterpret_cast<const uint8_t*>(reply), strlen(reply));
  }
  std::vector<Frame> out = drain_host(core);
  CHECK(out.size() == 1 && out[0].type == FEEDBACK && out[0].len == 2 + 5 * 8, "no feedback while pulling");
  core.poll(221);
  CHECK(core.tripped && core.torque_mask == 0 && core.armed_mask == 0, "no trip after 201 ms of silence");
  for (uint8_t b = 0; b < BOARDS; ++b) {
    std::string lines = drain_board(core, b);
    CHECK(lines == "w axis0.requested_state 1\nw axis1.requested_state 1\n", "board %u got '%s'", b, lines.c_str());
  }
  send(core, frame(4, ARM, {0x03, 0x00}), 300);
  CHECK(drain_board(core, 0) == "sc\nw axis0.controller.input_torque 0\nw axis0.controller.config.control_mode 3\n"
                                "w axis0.requested_state 8\nw axis1.controller.input_torque 0\n"
                                "w axis1.controller.config.control_mode 3\nw axis1.requested_state 8\n",
        "ARM did not put the motors in position control before closed loop");
  send(core, frame(5, SETPOINT, setpoints(0x03, 1.0f, 0.0f)), 300);
  CHECK(drain_board(core, 0) == "p 0 1.0000 0.000\np 1 2.0000 0.000\nf 1\n", "no setpoints after the re-arm");
}

static void test_mode_frames_are_checked_whole() {
  RelayCore core;
  send(core, frame(0, TORQUE, {0x03, 0x00, 0, 0, 0x80, 0xBF}), 0);  // two slots, one torque
  float nan = strtof("nan", nullptr);
  Bytes half = values(0x03, -0.2f);
  memcpy(half.data() + 6, &nan, 4);
  send(core, frame(1, TORQUE, half), 0);
  send(core, frame(2, HOLD, values(0x01, 3e5f)), 0);  // 3e9 units of 1e-4 turn: no `p` line carries it
  std::vector<Frame> out = drain_host(core);
  CHECK(out.size() == 3 && out[0].payload[0] == BAD_FRAME && out[1].payload[0] == BAD_FRAME &&
            out[2].payload[0] == BAD_FRAME, "malformed or unprintable mode frames were not refused");
  CHECK(drain_board(core, 0).empty() && core.torque_mask == 0, "a refused frame still wrote to the board");
  send(core, frame(3, TORQUE, values(0x05, -0.2f)), 0);
  send(core, frame(4, HOLD, values(0x01, 2.5f)), 0);
  out = drain_host(core);
  CHECK(acked(out, 3, TORQUE) && acked(out, 4, HOLD), "mode frames were not acknowledged");
  CHECK(core.torque_mask == 0x04, "HOLD of slot 0 left torque mask 0x%x", core.torque_mask);
  CHECK(drain_board(core, 0) == "c 0 -0.2000\nw axis0.controller.config.control_mode 3\np 0 2.5000 0 0\n",
        "HOLD did not hold board 0 motor 0");
}

static void test_feedback_and_timeouts() {
  RelayCore core;
  send(core, frame(0, SETPOINT, setpoints(0x1FF, 10.0f, 0.5f)), 1000);
  for (uint8_t b = 0; b < BOARDS; ++b) {
    std::string lines = drain_board(core, b);
    CHECK(lines.find("f 0\n") != std::string::npos, "board %u was not polled: '%s'", b, lines.c_str());
  }
  // Boards 0-3 answer; board 4 stays silent.
  for (uint8_t b = 0; b < 4; ++b) {
    char reply[32];
    int n = snprintf(reply, sizeof reply, "%d.250000 -0.500000\r\n", b);
    core.from_board(b, reinterpret_cast<uint8_t*>(reply), static_cast<size_t>(n));
  }
  CHECK(drain_host(core).empty(), "feedback sent before every board answered");
  core.poll(1009);
  CHECK(drain_host(core).size() == 1, "only the heartbeat is due at 9 ms");
  core.poll(1010);
  std::vector<Frame> out = drain_host(core);
  bool timeout = false, feedback = false;
  for (const Frame& f : out) {
    if (f.type == ERROR) timeout = f.payload[0] == BOARD_TIMEOUT && f.payload[1] == 4 && f.payload[2] == 0;
    if (f.type == FEEDBACK) {
      uint16_t mask = static_cast<uint16_t>(f.payload[0] | (f.payload[1] << 8));
      float pos;
      memcpy(&pos, f.payload + 2 + 8 * 3, 4);  // slot 6 = board 3 motor 0, the fourth slot in the mask
      feedback = mask == 0x55 && f.len == 2 + 4 * 8 && pos == 3.25f;
    }
  }
  CHECK(timeout, "no BOARD_TIMEOUT naming board 4 motor 0");
  CHECK(feedback, "no FEEDBACK frame with the four answers");
  // The next setpoint polls each board's other motor (round robin).
  send(core, frame(1, SETPOINT, setpoints(0x1FF, 10.0f, 0.5f)), 1020);
  CHECK(drain_board(core, 0).find("f 1\n") != std::string::npos, "board 0 was not polled on motor 1 next");
  CHECK(drain_board(core, 4).find("f 0\n") != std::string::npos, "board 4 (one motor) was not polled again");
  const char* bad = "invalid motor\r\n";
  core.from_board(0, reinterpret_cast<const uint8_t*>(bad), strlen(bad));
  out = drain_host(core);
  CHECK(!out.empty() && out[0].type == ERROR && out[0].payload[0] == BOARD_REPLY && out[0].payload[1] == 0 &&
            out[0].payload[2] == 1, "an error reply from board 0 motor 1 was not reported");
}

static void test_not_wired_and_bad_frames() {
  RelayCore core(3);  // a relay with three boards wired
  send(core, frame(0, SETPOINT, setpoints(0x0C1, 1.0f, 0.0f)), 0);  // slots 0, 6, 7
  std::vector<Frame> out = drain_host(core);
  CHECK(out.size() == 2 && out[0].payload[0] == NOT_WIRED && out[0].payload[1] == 3 && out[1].payload[2] == 1,
        "slots on a board without a port were not refused by name");
  CHECK(drain_board(core, 0).find("p 0 1.0000 0.000\n") == 0, "the wired slot was not forwarded");
  send(core, frame(1, 0x42, {}), 0);
  send(core, frame(2, SETPOINT, {0x03, 0x00, 1, 2, 3}), 0);
  out = drain_host(core);
  CHECK(out.size() == 2 && out[0].payload[0] == BAD_FRAME && out[1].payload[0] == BAD_FRAME,
        "an unknown type and a short setpoint were not refused");
}

static void test_garbage_and_gaps() {
  RelayCore core;
  srand(5);
  int sent = 0;
  for (uint8_t seq = 0; seq < 200; ++seq) {
    if (seq % 10 == 3) continue;  // one frame in ten lost
    Bytes b = frame(seq, HEARTBEAT, {});
    Bytes noise(static_cast<size_t>(rand() % 5));
    for (uint8_t& x : noise) x = static_cast<uint8_t>(rand());
    send(core, noise, seq);
    send(core, b, seq);
    ++sent;
  }
  core.poll(200);
  CHECK(core.host_seq_gaps == 20, "counted %u lost frames, 20 were lost", core.host_seq_gaps);
  std::vector<Frame> out = drain_host(core);
  CHECK(!out.empty() && out.back().type == HEARTBEAT, "no heartbeat after the noise");
}

int main(int argc, char** argv) {
  if (argc != 2) {
    fprintf(stderr, "usage: %s VECTORS\n", argv[0]);
    return 2;
  }
  run_vectors(argv[1]);
  test_watchdog(5000);
  test_watchdog(0xFFFFFF00u);  // millis() wraps after 49.7 days
  test_feedback_and_timeouts();
  test_torque_mode_and_the_watchdog();
  test_mode_frames_are_checked_whole();
  test_not_wired_and_bad_frames();
  test_garbage_and_gaps();
  printf("firmware: %d passed, %d failed\n", passed, failed);
  return failed ? 1 : 0;
}
