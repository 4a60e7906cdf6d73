// The Arduino relay's portable core: host framing and CRC, ODrive ASCII formatting and feedback parsing, the port
// map (slot = 2 * board + motor) and the host-silence watchdog. No Arduino headers, no heap: the sketch moves the
// bytes, the host tests (test/test_core.cpp, built by `make test`) check it against the same vectors as the
// Python side (daemon/transports/relay_protocol.py and daemon/sim/relay.py are its twins).
#pragma once

#include <stddef.h>
#include <stdint.h>

namespace relay {

const uint8_t SYNC = 0xA5;
const uint8_t HEADER = 4;  // sync, seq, type, len
const uint8_t CRC_BYTES = 2;
const uint8_t BOARDS = 5;
const uint8_t MOTORS_PER_BOARD = 2;
const uint8_t SLOTS = BOARDS * MOTORS_PER_BOARD;
const uint8_t MAX_PAYLOAD = 2 + SLOTS * 8;
const uint8_t MAX_FRAME = HEADER + MAX_PAYLOAD + CRC_BYTES;
const uint8_t POS_DECIMALS = 4;
const uint8_t VEL_DECIMALS = 3;
const uint8_t TORQUE_DECIMALS = 4;
const uint16_t MAX_LINE = 256;
const uint32_t REPLY_TIMEOUT_MS = 10;
const uint32_t HEARTBEAT_PERIOD_MS = 100;
const uint16_t DEFAULT_WATCHDOG_MS = 200;
const uint8_t NO_BOARD = 0xFF;
const uint8_t MAX_PENDING = 4;  // unanswered `f` polls per board

enum FrameType : uint8_t {
  SETPOINT = 0x01, POLL = 0x02, ARM = 0x03, IDLE = 0x04, CONFIG = 0x05, HEARTBEAT = 0x06, TORQUE = 0x07,
  HOLD = 0x08, FEEDBACK = 0x81, ACK = 0x82, ERROR = 0x83,
};

enum ErrorCode : uint8_t { BAD_FRAME = 1, BOARD_TIMEOUT = 2, BOARD_REPLY = 3, WATCHDOG = 4, NOT_WIRED = 5 };

const uint8_t FLAG_ARMED = 0x01;
const uint8_t FLAG_WATCHDOG_TRIPPED = 0x02;
const uint8_t AXIS_IDLE = 1;
const uint8_t AXIS_CLOSED_LOOP = 8;
const uint8_t CONTROL_TORQUE = 1;
const uint8_t CONTROL_POSITION = 3;
const size_t MAX_MODE_LINE = 48;  // the longest line below: "w axis0.controller.config.control_mode 3\n" is 41

uint16_t crc16(const uint8_t* data, size_t n, uint16_t crc = 0xFFFF);

// Writes sync..crc into out (at least HEADER + len + CRC_BYTES bytes); returns the frame's length.
size_t encode_frame(uint8_t seq, uint8_t type, const uint8_t* payload, uint8_t len, uint8_t* out);

struct Frame {
  uint8_t seq;
  uint8_t type;
  uint8_t len;
  uint8_t payload[MAX_PAYLOAD];
};

class FrameSink {
 public:
  virtual void on_frame(const Frame& frame) = 0;
};

// Byte stream -> frames. A bad CRC or an impossible length drops the sync byte and rescans what is buffered, so
// one corrupt frame costs at most itself (and one push may complete several frames).
class FrameParser {
 public:
  void push(uint8_t byte, FrameSink& sink);
  uint16_t crc_errors = 0;

 private:
  void scan(FrameSink& sink);
  void drop(size_t n);
  uint8_t buf_[MAX_FRAME];
  size_t n_ = 0;
};

// `value` (an f32) with `decimals` digits, rounded half away from zero after scaling in f32 arithmetic; returns
// the length written (no NUL), 0 when it does not fit 31 bits scaled.
size_t format_fixed(float value, uint8_t decimals, char* out);
// "p <motor> <pos> <vel>\n"; returns its length, 0 when a value cannot be printed.
size_t setpoint_line(uint8_t motor, float pos_turns, float vel_turns_s, char* out);
size_t poll_line(uint8_t motor, char* out);
size_t state_line(uint8_t motor, uint8_t state, char* out);
// "c <motor> <torque>\n" (ODrive's torque command: it sets torque mode and the torque at once); 0 when unprintable.
size_t torque_line(uint8_t motor, float torque_nm, char* out);
// "w axis<motor>.controller.config.control_mode <mode>\n": position control (3) takes the position estimate as its
// input, so switching to it moves nothing.
size_t control_mode_line(uint8_t motor, uint8_t mode, char* out);
// "w axis<motor>.controller.input_torque 0\n": no torque feed-forward (`p` lines leave it as the last `c` set it).
size_t zero_torque_line(uint8_t motor, char* out);
// "p <motor> <pos> 0 0\n": position control there, no velocity or torque feed-forward; 0 when unprintable.
size_t hold_line(uint8_t motor, float pos_turns, char* out);
// A board's answer to `f <motor>`: exactly "<number> <number>" after trimming whitespace; false otherwise.
bool parse_feedback_line(const char* line, size_t n, float* pos, float* vel);

inline uint8_t board_of(uint8_t slot) { return slot / MOTORS_PER_BOARD; }
inline uint8_t motor_of(uint8_t slot) { return slot % MOTORS_PER_BOARD; }

// The relay: host frames in, lines to the boards and frames to the host out, in the buffers below, which the
// caller drains. Time is passed in (millis() on the MEGA), wrap-safe.
class RelayCore final : public FrameSink {
 public:
  explicit RelayCore(uint8_t boards = BOARDS);

  void from_host(const uint8_t* data, size_t n, uint32_t now_ms);
  void from_board(uint8_t board, const uint8_t* data, size_t n);
  // Reply timeouts, the host-silence watchdog and the heartbeat.
  void poll(uint32_t now_ms);
  void on_frame(const Frame& frame) override;

  static const size_t HOST_BUFFER = 256;
  static const size_t BOARD_BUFFER = 256;  // an ARM of two motors is 207 bytes
  uint8_t to_host[HOST_BUFFER];
  size_t to_host_len = 0;
  uint8_t to_board[BOARDS][BOARD_BUFFER];
  size_t to_board_len[BOARDS] = {};
  uint16_t overflows = 0;  // bytes dropped because a buffer was full (the caller drained too late)

  uint16_t armed_mask = 0;  // slots in closed loop, as far as the relay asked
  uint16_t torque_mask = 0;  // slots in torque mode: SETPOINT writes them no `p` line, only polls them
  bool tripped = false;
  uint16_t watchdog_ms = DEFAULT_WATCHDOG_MS;
  uint16_t host_seq_gaps = 0;

 private:
  struct Pending {
    uint8_t slot;
    uint32_t deadline_ms;
  };
  struct Board {
    char line[MAX_LINE];
    uint16_t line_len = 0;
    Pending pending[MAX_PENDING];
    uint8_t pending_len = 0;
    int8_t last_polled = -1;
  };

  void handle(const Frame& frame);
  // A payload of a slot mask and `per_slot` bytes for each slot in it; false when malformed.
  bool slot_payload(const Frame& frame, uint8_t per_slot, uint16_t* mask);
  bool handle_setpoint(const Frame& frame);
  bool handle_mode(const Frame& frame);
  bool wired(uint8_t slot);
  void send(uint8_t type, const uint8_t* payload, uint8_t len);
  void error(uint8_t code, uint8_t board, uint8_t motor);
  void ack(const Frame& frame);
  void to_board_text(uint8_t board, const char* text, size_t n);
  void poll_slot(uint8_t slot);
  void pop_pending(Board& board);
  void flush_feedback();
  void trip();

  FrameParser parser_;
  uint8_t boards_;
  Board board_[BOARDS];
  uint8_t seq_ = 0;
  bool host_seen_ = false;
  uint8_t last_host_seq_ = 0;
  uint32_t now_ms_ = 0;
  uint32_t last_host_ms_ = 0;
  uint32_t last_heartbeat_ms_ = 0;
  bool heartbeat_sent_ = false;
  uint16_t feedback_mask_ = 0;
  float feedback_[SLOTS][2];
};

}  // namespace relay
