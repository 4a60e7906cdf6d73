#include "relay_core.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

namespace relay {

namespace {

const float POW10[] = {1.0f, 10.0f, 100.0f, 1000.0f, 10000.0f, 100000.0f};
const uint32_t UPOW10[] = {1, 10, 100, 1000, 10000, 100000};

uint16_t get_u16(const uint8_t* p) { return static_cast<uint16_t>(p[0] | (p[1] << 8)); }

void put_f32(uint8_t* p, float value) { memcpy(p, &value, 4); }  // AVR and x86 are both little-endian

float get_f32(const uint8_t* p) {
  float value;
  memcpy(&value, p, 4);
  return value;
}

size_t put_uint(uint32_t value, char* out) {
  char digits[10];
  size_t n = 0;
  do {
    digits[n++] = static_cast<char>('0' + value % 10);
    value /= 10;
  } while (value);
  for (size_t i = 0; i < n; ++i) out[i] = digits[n - 1 - i];
  return n;
}

bool is_space(char c) { return c == ' ' || c == '\r' || c == '\n' || c == '\t' || c == '\v' || c == '\f'; }
bool is_digit(char c) { return c >= '0' && c <= '9'; }

// [+-]?digits(.digits?)?([eE][+-]?digits)? or [+-]?.digits(...)? : a plain decimal number, nothing else.
bool is_number(const char* s, size_t n) {
  size_t i = 0, mantissa = 0;
  if (i < n && (s[i] == '+' || s[i] == '-')) ++i;
  while (i < n && is_digit(s[i])) ++i, ++mantissa;
  if (i < n && s[i] == '.') {
    ++i;
    while (i < n && is_digit(s[i])) ++i, ++mantissa;
  }
  if (!mantissa) return false;
  if (i < n && (s[i] == 'e' || s[i] == 'E')) {
    ++i;
    if (i < n && (s[i] == '+' || s[i] == '-')) ++i;
    size_t exponent = 0;
    while (i < n && is_digit(s[i])) ++i, ++exponent;
    if (!exponent) return false;
  }
  return i == n;
}

bool parse_number(const char* s, size_t n, float* out) {
  if (n == 0 || n > 40 || !is_number(s, n)) return false;
  char text[41];
  memcpy(text, s, n);
  text[n] = 0;
  double value = strtod(text, nullptr);
  *out = static_cast<float>(value);
  return isfinite(*out);
}

}  // namespace

uint16_t crc16(const uint8_t* data, size_t n, uint16_t crc) {
  for (size_t i = 0; i < n; ++i) {
    crc ^= static_cast<uint16_t>(data[i] << 8);
    for (uint8_t bit = 0; bit < 8; ++bit)
      crc = (crc & 0x8000) ? static_cast<uint16_t>((crc << 1) ^ 0x1021) : static_cast<uint16_t>(crc << 1);
  }
  return crc;
}

size_t encode_frame(uint8_t seq, uint8_t type, const uint8_t* payload, uint8_t len, uint8_t* out) {
  out[0] = SYNC;
  out[1] = seq;
  out[2] = type;
  out[3] = len;
  if (len) memcpy(out + HEADER, payload, len);
  uint16_t crc = crc16(out + 1, HEADER - 1 + len);
  out[HEADER + len] = static_cast<uint8_t>(crc & 0xFF);
  out[HEADER + len + 1] = static_cast<uint8_t>(crc >> 8);
  return HEADER + len + CRC_BYTES;
}

// ----- the frame parser -----------------------------------------------------------------------------------------

void FrameParser::drop(size_t n) {
  memmove(buf_, buf_ + n, n_ - n);
  n_ -= n;
}

void FrameParser::push(uint8_t byte, FrameSink& sink) {
  buf_[n_++] = byte;  // scan() never leaves a full buffer behind, so there is always room
  scan(sink);
}

void FrameParser::scan(FrameSink& sink) {
  for (;;) {
    size_t start = 0;
    while (start < n_ && buf_[start] != SYNC) ++start;
    drop(start);
    if (n_ < HEADER) return;
    uint8_t len = buf_[3];
    if (len > MAX_PAYLOAD) {
      drop(1);
      continue;
    }
    size_t end = HEADER + len + CRC_BYTES;
    if (n_ < end) return;
    uint16_t crc = crc16(buf_ + 1, HEADER - 1 + len);
    if (crc != get_u16(buf_ + end - 2)) {
      ++crc_errors;
      drop(1);
      continue;
    }
    Frame frame;
    frame.seq = buf_[1];
    frame.type = buf_[2];
    frame.len = len;
    memcpy(frame.payload, buf_ + HEADER, len);
    drop(end);
    sink.on_frame(frame);
  }
}

// ----- ODrive ASCII ---------------------------------------------------------------------------------------------

size_t format_fixed(float value, uint8_t decimals, char* out) {
  float scaled = value * POW10[decimals];
  float magnitude = fabsf(scaled);
  if (!(magnitude < 2147483648.0f)) return 0;
  // At 2^23 and above an f32 is already whole; below it, adding 0.5 is exact, so both round like Python's.
  uint32_t units = magnitude >= 8388608.0f ? static_cast<uint32_t>(magnitude)
                                           : static_cast<uint32_t>(floorf(magnitude + 0.5f));
  size_t n = 0;
  if (scaled < 0 && units) out[n++] = '-';
  n += put_uint(units / UPOW10[decimals], out + n);
  out[n++] = '.';
  uint32_t frac = units % UPOW10[decimals];
  for (uint8_t d = decimals; d > 0; --d) {
    out[n + d - 1] = static_cast<char>('0' + frac % 10);
    frac /= 10;
  }
  return n + decimals;
}

namespace {

size_t put_text(const char* text, char* out) {
  size_t n = strlen(text);
  memcpy(out, text, n);
  return n;
}

// "<name> <motor>", then " <value>" for each value with its decimals, then `tail`; 0 when a value cannot be printed.
size_t motor_command(char name, uint8_t motor, const float* values, const uint8_t* decimals, uint8_t count,
                     const char* tail, char* out) {
  out[0] = name;
  out[1] = ' ';
  out[2] = static_cast<char>('0' + motor);
  size_t n = 3;
  for (uint8_t i = 0; i < count; ++i) {
    out[n++] = ' ';
    size_t w = format_fixed(values[i], decimals[i], out + n);
    if (!w) return 0;
    n += w;
  }
  return n + put_text(tail, out + n);
}

// "w axis<motor><property><value>\n", a property write.
size_t property_line(uint8_t motor, const char* property, uint32_t value, char* out) {
  size_t n = put_text("w axis", out);
  out[n++] = static_cast<char>('0' + motor);
  n += put_text(property, out + n);
  n += put_uint(value, out + n);
  out[n++] = '\n';
  return n;
}

}  // namespace

size_t setpoint_line(uint8_t motor, float pos_turns, float vel_turns_s, char* out) {
  const float values[] = {pos_turns, vel_turns_s};
  const uint8_t decimals[] = {POS_DECIMALS, VEL_DECIMALS};
  return motor_command('p', motor, values, decimals, 2, "\n", out);
}

size_t poll_line(uint8_t motor, char* out) { return motor_command('f', motor, nullptr, nullptr, 0, "\n", out); }

size_t state_line(uint8_t motor, uint8_t state, char* out) {
  return property_line(motor, ".requested_state ", state, out);
}

size_t torque_line(uint8_t motor, float torque_nm, char* out) {
  const uint8_t decimals[] = {TORQUE_DECIMALS};
  return motor_command('c', motor, &torque_nm, decimals, 1, "\n", out);
}

size_t control_mode_line(uint8_t motor, uint8_t mode, char* out) {
  return property_line(motor, ".controller.config.control_mode ", mode, out);
}

size_t zero_torque_line(uint8_t motor, char* out) { return property_line(motor, ".controller.input_torque ", 0, out); }

size_t hold_line(uint8_t motor, float pos_turns, char* out) {
  const uint8_t decimals[] = {POS_DECIMALS};
  return motor_command('p', motor, &pos_turns, decimals, 1, " 0 0\n", out);
}

bool parse_feedback_line(const char* line, size_t n, float* pos, float* vel) {
  size_t start = 0;
  while (start < n && is_space(line[start])) ++start;
  while (n > start && is_space(line[n - 1])) --n;
  size_t space = start;
  while (space < n && line[space] != ' ') ++space;
  if (space >= n) return false;
  for (size_t i = space + 1; i < n; ++i)
    if (line[i] == ' ') return false;  // exactly two fields
  return parse_number(line + start, space - start, pos) && parse_number(line + space + 1, n - space - 1, vel);
}

// ----- the relay ------------------------------------------------------------------------------------------------

RelayCore::RelayCore(uint8_t boards) : boards_(boards > BOARDS ? BOARDS : boards) {}

void RelayCore::send(uint8_t type, const uint8_t* payload, uint8_t len) {
  if (to_host_len + HEADER + len + CRC_BYTES > HOST_BUFFER) {
    ++overflows;
    return;
  }
  to_host_len += encode_frame(seq_++, type, payload, len, to_host + to_host_len);
}

void RelayCore::error(uint8_t code, uint8_t board, uint8_t motor) {
  const uint8_t payload[3] = {code, board, motor};
  send(ERROR, payload, 3);
}

void RelayCore::ack(const Frame& frame) {
  const uint8_t payload[2] = {frame.seq, frame.type};
  send(ACK, payload, 2);
}

void RelayCore::to_board_text(uint8_t board, const char* text, size_t n) {
  if (to_board_len[board] + n > BOARD_BUFFER) {
    ++overflows;
    return;
  }
  memcpy(to_board[board] + to_board_len[board], text, n);
  to_board_len[board] += n;
}

bool RelayCore::wired(uint8_t slot) {
  if (board_of(slot) < boards_) return true;
  error(NOT_WIRED, board_of(slot), motor_of(slot));
  return false;
}

void RelayCore::from_host(const uint8_t* data, size_t n, uint32_t now_ms) {
  now_ms_ = now_ms;
  for (size_t i = 0; i < n; ++i) parser_.push(data[i], *this);
}

void RelayCore::on_frame(const Frame& frame) {
  last_host_ms_ = now_ms_;
  if (host_seen_) host_seq_gaps += static_cast<uint8_t>(frame.seq - last_host_seq_ - 1);
  host_seen_ = true;
  last_host_seq_ = frame.seq;
  handle(frame);
}

void RelayCore::poll_slot(uint8_t slot) {
  Board& board = board_[board_of(slot)];
  if (board.pending_len >= MAX_PENDING) return;
  board.pending[board.pending_len++] = {slot, now_ms_ + REPLY_TIMEOUT_MS};
  board.last_polled = static_cast<int8_t>(slot);
  char line[4];
  to_board_text(board_of(slot), line, poll_line(motor_of(slot), line));
}

bool RelayCore::slot_payload(const Frame& frame, uint8_t per_slot, uint16_t* mask) {
  if (frame.len < 2) return false;
  *mask = get_u16(frame.payload);
  if (*mask >> SLOTS) return false;
  uint8_t count = 0;
  for (uint8_t s = 0; s < SLOTS; ++s) count = static_cast<uint8_t>(count + ((*mask >> s) & 1));
  return frame.len == 2 + per_slot * count;
}

bool RelayCore::handle_setpoint(const Frame& frame) {
  uint16_t mask;
  if (!slot_payload(frame, 8, &mask)) return false;
  uint16_t polled = 0;
  uint8_t k = 0;
  for (uint8_t s = 0; s < SLOTS; ++s) {
    if (!((mask >> s) & 1)) continue;
    const uint8_t* pair = frame.payload + 2 + 8 * k++;
    if (!wired(s)) continue;
    polled |= static_cast<uint16_t>(1u << s);
    if ((torque_mask >> s) & 1) continue;  // `p` would switch it back to position control: polled only
    char line[40];
    size_t n = setpoint_line(motor_of(s), get_f32(pair), get_f32(pair + 4), line);
    if (!n) return false;  // a value no `p` line can carry: the host broke its limits
    to_board_text(board_of(s), line, n);
  }
  // One `f` per board: the first slot after the one polled last, else the board's first slot (round robin).
  for (uint8_t b = 0; b < boards_; ++b) {
    Board& board = board_[b];
    if (board.pending_len) continue;
    int8_t first = -1, later = -1;
    for (uint8_t m = 0; m < MOTORS_PER_BOARD; ++m) {
      uint8_t s = static_cast<uint8_t>(b * MOTORS_PER_BOARD + m);
      if (!((polled >> s) & 1)) continue;
      if (first < 0) first = static_cast<int8_t>(s);
      if (later < 0 && s > board.last_polled) later = static_cast<int8_t>(s);
    }
    if (first >= 0) poll_slot(static_cast<uint8_t>(later >= 0 ? later : first));
  }
  return true;
}

bool RelayCore::handle_mode(const Frame& frame) {
  uint16_t mask;
  if (!slot_payload(frame, 4, &mask)) return false;
  bool pull = frame.type == TORQUE;
  char line[MAX_MODE_LINE];
  // Every value printed before any line is queued: a frame is refused whole, never half done.
  for (uint8_t k = 0; 2 + 4 * k < frame.len; ++k) {
    float value = get_f32(frame.payload + 2 + 4 * k);
    if (!(pull ? torque_line(0, value, line) : hold_line(0, value, line))) return false;
  }
  uint16_t done = 0;
  uint8_t k = 0;
  for (uint8_t s = 0; s < SLOTS; ++s) {
    if (!((mask >> s) & 1)) continue;
    float value = get_f32(frame.payload + 2 + 4 * k++);
    if (!wired(s)) continue;
    uint8_t b = board_of(s), m = motor_of(s);
    if (pull) {
      to_board_text(b, line, torque_line(m, value, line));
    } else {
      to_board_text(b, line, control_mode_line(m, CONTROL_POSITION, line));
      to_board_text(b, line, hold_line(m, value, line));
    }
    done |= static_cast<uint16_t>(1u << s);
  }
  torque_mask = pull ? static_cast<uint16_t>(torque_mask | done) : static_cast<uint16_t>(torque_mask & ~done);
  ack(frame);
  return true;
}

void RelayCore::handle(const Frame& frame) {
  bool ok = true;
  switch (frame.type) {
    case SETPOINT:
      ok = handle_setpoint(frame);
      break;
    case TORQUE:
    case HOLD:
      ok = handle_mode(frame);
      break;
    case POLL:
    case ARM:
    case IDLE: {
      if (frame.len != 2 || (get_u16(frame.payload) >> SLOTS)) {
        ok = false;
        break;
      }
      uint16_t mask = get_u16(frame.payload);
      uint16_t slots = 0;
      for (uint8_t s = 0; s < SLOTS; ++s)
        if (((mask >> s) & 1) && wired(s)) slots |= static_cast<uint16_t>(1u << s);
      if (frame.type == POLL) {
        for (uint8_t s = 0; s < SLOTS; ++s)
          if ((slots >> s) & 1) poll_slot(s);
        break;
      }
      bool arm = frame.type == ARM;
      char line[MAX_MODE_LINE];
      if (arm) {
        for (uint8_t b = 0; b < boards_; ++b)
          if ((slots >> (b * MOTORS_PER_BOARD)) & 0x3) to_board_text(b, "sc\n", 3);
        tripped = false;
      }
      for (uint8_t s = 0; s < SLOTS; ++s) {
        if (!((slots >> s) & 1)) continue;
        uint8_t b = board_of(s), m = motor_of(s);
        if (arm) {  // a motor idled while it pulled is never armed pulling
          to_board_text(b, line, zero_torque_line(m, line));
          to_board_text(b, line, control_mode_line(m, CONTROL_POSITION, line));
        }
        to_board_text(b, line, state_line(m, arm ? AXIS_CLOSED_LOOP : AXIS_IDLE, line));
      }
      armed_mask = arm ? static_cast<uint16_t>(armed_mask | slots) : static_cast<uint16_t>(armed_mask & ~slots);
      torque_mask = static_cast<uint16_t>(torque_mask & ~slots);
      ack(frame);
      break;
    }
    case CONFIG:
      if (frame.len != 2) {
        ok = false;
        break;
      }
      watchdog_ms = get_u16(frame.payload);
      if (!watchdog_ms) watchdog_ms = 1;
      ack(frame);
      break;
    case HEARTBEAT:
      ok = frame.len == 0;
      break;
    default:
      ok = false;
  }
  if (!ok) error(BAD_FRAME, NO_BOARD, 0);
}

void RelayCore::pop_pending(Board& board) {
  for (uint8_t i = 1; i < board.pending_len; ++i) board.pending[i - 1] = board.pending[i];
  --board.pending_len;
}

void RelayCore::from_board(uint8_t index, const uint8_t* data, size_t n) {
  if (index >= boards_) return;
  Board& board = board_[index];
  for (size_t i = 0; i < n; ++i) {
    if (data[i] != '\n') {
      if (board.line_len < MAX_LINE) board.line[board.line_len++] = static_cast<char>(data[i]);
      continue;
    }
    size_t len = board.line_len;
    board.line_len = 0;
    if (!board.pending_len) continue;  // nothing asked: `w` and `sc` are silent, so this is noise
    uint8_t slot = board.pending[0].slot;
    pop_pending(board);
    float pos, vel;
    if (parse_feedback_line(board.line, len, &pos, &vel)) {
      feedback_[slot][0] = pos;
      feedback_[slot][1] = vel;
      feedback_mask_ = static_cast<uint16_t>(feedback_mask_ | (1u << slot));
    } else {
      error(BOARD_REPLY, index, motor_of(slot));
    }
    flush_feedback();
  }
}

void RelayCore::flush_feedback() {
  if (!feedback_mask_) return;
  for (uint8_t b = 0; b < boards_; ++b)
    if (board_[b].pending_len) return;
  uint8_t payload[MAX_PAYLOAD];
  payload[0] = static_cast<uint8_t>(feedback_mask_ & 0xFF);
  payload[1] = static_cast<uint8_t>(feedback_mask_ >> 8);
  uint8_t len = 2;
  for (uint8_t s = 0; s < SLOTS; ++s) {
    if (!((feedback_mask_ >> s) & 1)) continue;
    put_f32(payload + len, feedback_[s][0]);
    put_f32(payload + len + 4, feedback_[s][1]);
    len = static_cast<uint8_t>(len + 8);
  }
  send(FEEDBACK, payload, len);
  feedback_mask_ = 0;
}

void RelayCore::trip() {
  char line[MAX_MODE_LINE];
  for (uint8_t b = 0; b < boards_; ++b)
    for (uint8_t m = 0; m < MOTORS_PER_BOARD; ++m) to_board_text(b, line, state_line(m, AXIS_IDLE, line));
  armed_mask = 0;
  torque_mask = 0;
  tripped = true;
  error(WATCHDOG, NO_BOARD, 0);
}

void RelayCore::poll(uint32_t now_ms) {
  now_ms_ = now_ms;
  for (uint8_t b = 0; b < boards_; ++b) {
    Board& board = board_[b];
    // Wrap-safe: a deadline has passed when now - deadline, as a signed difference, is not negative.
    while (board.pending_len && static_cast<int32_t>(now_ms - board.pending[0].deadline_ms) >= 0) {
      uint8_t slot = board.pending[0].slot;
      pop_pending(board);
      error(BOARD_TIMEOUT, b, motor_of(slot));
      flush_feedback();
    }
  }
  if (host_seen_ && !tripped && now_ms - last_host_ms_ > watchdog_ms) trip();
  if (!heartbeat_sent_ || now_ms - last_heartbeat_ms_ >= HEARTBEAT_PERIOD_MS) {
    heartbeat_sent_ = true;
    last_heartbeat_ms_ = now_ms;
    uint8_t flags = static_cast<uint8_t>((armed_mask ? FLAG_ARMED : 0) | (tripped ? FLAG_WATCHDOG_TRIPPED : 0));
    const uint8_t payload[5] = {flags, static_cast<uint8_t>(parser_.crc_errors & 0xFF),
                                static_cast<uint8_t>(parser_.crc_errors >> 8),
                                static_cast<uint8_t>(host_seq_gaps & 0xFF), static_cast<uint8_t>(host_seq_gaps >> 8)};
    send(HEARTBEAT, payload, 5);
  }
}

}  // namespace relay
