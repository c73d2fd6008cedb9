// A CANopen SDO client (CiA 301 §7.2.4): one transfer at a time with one
// server, expedited or segmented, upload (read) or download (write), with a
// bounded timeout and the abort codes decoded by name. Deterministic and
// allocation-free like the node it serves: start a transfer, hand it every
// frame received (on_frame), and let it append its next request to the
// tick's frames (poll) until it is done, aborted or timed out.
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstring>

#include "ehservo/can/can_frame.hpp"
#include "ehservo/can/canopen.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

namespace canopen {

inline constexpr std::uint32_t sdo_request_cob_id(std::uint8_t node) noexcept { return 0x600U + node; }
inline constexpr std::uint32_t sdo_response_cob_id(std::uint8_t node) noexcept { return 0x580U + node; }

// SDO abort codes (CiA 301 table 22) by name; "unknown abort code" otherwise.
inline const char* sdo_abort_name(std::uint32_t code) noexcept {
  switch (code) {
    case 0x05030000: return "toggle bit not alternated";
    case 0x05040000: return "SDO protocol timed out";
    case 0x05040001: return "command specifier not valid or unknown";
    case 0x05040005: return "out of memory";
    case 0x06010000: return "unsupported access to an object";
    case 0x06010001: return "attempt to read a write only object";
    case 0x06010002: return "attempt to write a read only object";
    case 0x06020000: return "object does not exist in the object dictionary";
    case 0x06040041: return "object cannot be mapped to the PDO";
    case 0x06040042: return "the number and length of the objects to be mapped would exceed the PDO length";
    case 0x06040043: return "general parameter incompatibility";
    case 0x06040047: return "general internal incompatibility in the device";
    case 0x06060000: return "access failed due to a hardware error";
    case 0x06070010: return "data type does not match, length of service parameter does not match";
    case 0x06070012: return "data type does not match, length of service parameter too high";
    case 0x06070013: return "data type does not match, length of service parameter too low";
    case 0x06090011: return "sub-index does not exist";
    case 0x06090030: return "invalid value for parameter";
    case 0x06090031: return "value of parameter written too high";
    case 0x06090032: return "value of parameter written too low";
    case 0x06090036: return "maximum value is less than minimum value";
    case 0x08000000: return "general error";
    case 0x08000020: return "data cannot be transferred or stored to the application";
    case 0x08000021: return "data cannot be transferred because of local control";
    case 0x08000022: return "data cannot be transferred because of the present device state";
    case 0x08000023: return "object dictionary dynamic generation fails or no object dictionary is present";
    case 0x08000024: return "no data available";
    default: return "unknown abort code";
  }
}

}  // namespace canopen

class SdoClient {
 public:
  enum class State : std::uint8_t { kIdle, kBusy, kDone, kAborted, kTimedOut };
  static constexpr std::size_t kMaxData = 32;  // the longest value a transfer carries

  // Starts reading index:sub of `node`. Allocates nothing.
  void upload(std::uint8_t node, std::uint16_t index, std::uint8_t sub, Scalar timeout_s) noexcept {
    begin(node, index, sub, timeout_s, Step::kInitiateUpload);
    size_ = 0;
  }

  // Starts writing `n` bytes (n ≤ kMaxData; more is cut) to index:sub of
  // `node`: expedited for 1 to 4 bytes, segmented otherwise (an expedited
  // request cannot indicate 0 bytes).
  void download(std::uint8_t node, std::uint16_t index, std::uint8_t sub, const std::uint8_t* data, std::size_t n,
                Scalar timeout_s) noexcept {
    begin(node, index, sub, timeout_s, Step::kInitiateDownload);
    size_ = n < kMaxData ? n : kMaxData;
    std::memcpy(data_, data, size_);
  }
  void download_u32(std::uint8_t node, std::uint16_t index, std::uint8_t sub, std::uint32_t value, std::size_t n,
                    Scalar timeout_s) noexcept {
    std::uint8_t bytes[4];
    for (int i = 0; i < 4; ++i) bytes[i] = static_cast<std::uint8_t>(value >> (8 * i));
    download(node, index, sub, bytes, n, timeout_s);
  }

  // Times the transfer out `timeout_s` after its request went out
  // unanswered; the abort that tells the server goes out with the next
  // poll(). Apart from poll() so that a caller can decide on the outcome
  // before it sends anything.
  void expire(Scalar t) noexcept {
    if (state_ == State::kBusy && awaiting_ && t - sent_at_ > timeout_s_) {
      abort_code_ = 0x05040000;
      state_ = State::kTimedOut;
      abort_pending_ = true;
    }
  }

  // Times the transfer out (expire), then appends to `out` (a FrameList) the
  // pending abort or the transfer's next request, if one is due.
  template <class Frames>
  void poll(Scalar t, Frames& out) noexcept {
    expire(t);
    if (abort_pending_) {
      abort_pending_ = false;
      send_abort(out);
    }
    if (state_ != State::kBusy || awaiting_) return;
    CanFrame f;
    f.id = canopen::sdo_request_cob_id(node_);
    f.dlc = 8;
    switch (step_) {
      case Step::kInitiateUpload:
        f.data[0] = 0x40;
        put_address(f);
        break;
      case Step::kUploadSegment:
        f.data[0] = static_cast<std::uint8_t>(0x60 | (toggle_ << 4));
        break;
      case Step::kInitiateDownload:
        put_address(f);
        if (expedited()) {  // expedited, size indicated: 0x2F, 0x2B, 0x27, 0x23 for 1-4 bytes
          f.data[0] = static_cast<std::uint8_t>(0x23 | ((4 - size_) << 2));
          std::memcpy(&f.data[4], data_, size_);
        } else {  // segmented, size indicated in bytes 4-7 (0 bytes too: expedited cannot say 0)
          f.data[0] = 0x21;
          canopen::put_u32(f, 4, static_cast<std::uint32_t>(size_));
        }
        break;
      case Step::kDownloadSegment: {
        const std::size_t left = size_ - offset_, n = left < 7 ? left : 7;
        f.data[0] = static_cast<std::uint8_t>((toggle_ << 4) | ((7 - n) << 1) | (n == left ? 1 : 0));
        std::memcpy(&f.data[1], data_ + offset_, n);
        segment_ = n;
        break;
      }
    }
    if (out.push(f)) {
      awaiting_ = true;
      sent_at_ = t;
    }
  }

  // Hands the client a received frame: true if it was this transfer's
  // server answering (consumed), false otherwise.
  // An abort, or an initiate response, naming another object than this
  // transfer's is not this transfer's answer (a stray one, say to a previous
  // master's request, or to another client's of the same server): not
  // consumed, the transfer goes on (and times out if nothing else comes).
  bool on_frame(const CanFrame& f) noexcept {
    if (state_ != State::kBusy || !awaiting_ || f.error || f.extended || f.remote ||
        f.id != canopen::sdo_response_cob_id(node_))
      return false;
    const bool names_an_object = f.dlc == 8 && (f.data[0] == 0x80 || (step_ == Step::kInitiateUpload &&
                                                                        (f.data[0] & 0xE0) == 0x40) ||
                                                (step_ == Step::kInitiateDownload && f.data[0] == 0x60));
    if (names_an_object && !address_matches(f)) return false;
    if (f.dlc == 8 && f.data[0] == 0x80) {  // the server aborted this transfer
      awaiting_ = false;
      abort_code_ = canopen::get_u32(f, 4);
      state_ = State::kAborted;
      return true;
    }
    awaiting_ = false;
    if (f.dlc != 8) return protocol_error(0x05040001);
    const std::uint8_t cs = f.data[0];
    switch (step_) {
      case Step::kInitiateUpload:
        if ((cs & 0xE0) != 0x40) return protocol_error(0x05040001);
        if (cs & 0x02) {  // expedited: the data are here
          size_ = (cs & 0x01) ? 4 - ((cs >> 2) & 0x3) : 4;
          std::memcpy(data_, &f.data[4], size_);
          state_ = State::kDone;
        } else {  // segmented: segments follow, the size in bytes 4-7 when indicated (s = 1)
          indicated_ = (cs & 0x01) ? canopen::get_u32(f, 4) : kSizeNotIndicated;
          if (indicated_ != kSizeNotIndicated && indicated_ > kMaxData) return protocol_error(0x05040005);
          offset_ = 0;
          toggle_ = 0;
          step_ = Step::kUploadSegment;
        }
        return true;
      case Step::kUploadSegment: {
        if ((cs & 0xE0) != 0x00) return protocol_error(0x05040001);
        if (((cs >> 4) & 1) != toggle_) return protocol_error(0x05030000);
        const std::size_t n = 7 - ((cs >> 1) & 0x7);
        if (offset_ + n > kMaxData) return protocol_error(0x05040005);
        // More than the initiate response indicated, or (at the last
        // segment) less: the length does not match (CiA 301 table 22).
        if (indicated_ != kSizeNotIndicated && offset_ + n > indicated_) return protocol_error(0x06070012);
        std::memcpy(data_ + offset_, &f.data[1], n);
        offset_ += n;
        if (cs & 0x01) {
          if (indicated_ != kSizeNotIndicated && offset_ != indicated_) return protocol_error(0x06070013);
          size_ = offset_;
          state_ = State::kDone;
        } else {
          toggle_ ^= 1;
        }
        return true;
      }
      case Step::kInitiateDownload:
        if (cs != 0x60) return protocol_error(0x05040001);
        if (expedited()) {
          state_ = State::kDone;
        } else {
          offset_ = 0;
          toggle_ = 0;
          step_ = Step::kDownloadSegment;
        }
        return true;
      case Step::kDownloadSegment:
        if ((cs & 0xEF) != 0x20) return protocol_error(0x05040001);
        if (((cs >> 4) & 1) != toggle_) return protocol_error(0x05030000);
        offset_ += segment_;
        if (offset_ >= size_)
          state_ = State::kDone;
        else
          toggle_ ^= 1;
        return true;
    }
    return true;
  }

  State state() const noexcept { return state_; }
  bool busy() const noexcept { return state_ == State::kBusy; }
  std::uint32_t abort_code() const noexcept { return abort_code_; }  // kAborted, or sent by this client
  std::uint16_t index() const noexcept { return index_; }
  std::uint8_t sub() const noexcept { return sub_; }
  // An upload's value, little-endian, its first 4 bytes as a number.
  std::uint32_t value_u32() const noexcept {
    std::uint32_t v = 0;
    for (std::size_t i = 0; i < size_ && i < 4; ++i) v |= static_cast<std::uint32_t>(data_[i]) << (8 * i);
    return v;
  }
  std::size_t size() const noexcept { return size_; }
  const std::uint8_t* data() const noexcept { return data_; }

 private:
  enum class Step : std::uint8_t { kInitiateUpload, kUploadSegment, kInitiateDownload, kDownloadSegment };

  void begin(std::uint8_t node, std::uint16_t index, std::uint8_t sub, Scalar timeout_s, Step step) noexcept {
    node_ = node;
    index_ = index;
    sub_ = sub;
    timeout_s_ = timeout_s;
    step_ = step;
    state_ = State::kBusy;
    awaiting_ = false;
    abort_code_ = 0;
    offset_ = 0;
    toggle_ = 0;
    indicated_ = kSizeNotIndicated;
  }

  // A download of 1 to 4 bytes goes in the initiate request; 0 bytes, or
  // more than 4, segmented.
  bool expedited() const noexcept { return size_ >= 1 && size_ <= 4; }

  void put_address(CanFrame& f) const noexcept {
    f.data[1] = static_cast<std::uint8_t>(index_ & 0xFF);
    f.data[2] = static_cast<std::uint8_t>(index_ >> 8);
    f.data[3] = sub_;
  }
  bool address_matches(const CanFrame& f) const noexcept {
    return canopen::get_u16(f, 1) == index_ && f.data[3] == sub_;
  }

  // The server broke the protocol: the client aborts the transfer with
  // `code` (the abort frame goes out with the next poll).
  bool protocol_error(std::uint32_t code) noexcept {
    abort_code_ = code;
    state_ = State::kAborted;
    abort_pending_ = true;
    return true;
  }
  template <class Frames>
  void send_abort(Frames& out) const noexcept {
    CanFrame f;
    f.id = canopen::sdo_request_cob_id(node_);
    f.dlc = 8;
    f.data[0] = 0x80;
    put_address(f);
    canopen::put_u32(f, 4, abort_code_);
    out.push(f);
  }

 private:
  State state_ = State::kIdle;
  Step step_ = Step::kInitiateUpload;
  bool awaiting_ = false;
  bool abort_pending_ = false;
  std::uint8_t node_ = 0;
  std::uint16_t index_ = 0;
  std::uint8_t sub_ = 0;
  std::uint8_t toggle_ = 0;
  Scalar timeout_s_ = 0;
  Scalar sent_at_ = 0;
  std::uint32_t abort_code_ = 0;
  std::uint8_t data_[kMaxData] = {};
  std::size_t size_ = 0;
  std::size_t offset_ = 0;
  std::size_t segment_ = 0;  // bytes of the download segment in flight
  static constexpr std::uint32_t kSizeNotIndicated = 0xFFFFFFFFu;
  std::uint32_t indicated_ = kSizeNotIndicated;  // a segmented upload's size, as its initiate response said
};

}  // namespace ehservo
