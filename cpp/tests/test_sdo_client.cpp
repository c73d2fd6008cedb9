// can/sdo_client.hpp against a server written here from CiA 301 §7.2.4:
// expedited and segmented upload and download, the server's aborts, a
// server that stays silent (timeout) and one that breaks the toggle bit.
#include "ehservo/can/sdo_client.hpp"

#include <doctest/doctest.h>

#include <cstring>
#include <map>
#include <string>
#include <utility>
#include <vector>

using namespace ehservo;

namespace {

using Frames = FrameList<8>;

// One SDO server: an object dictionary of byte strings, one transfer at a time.
struct Server {
  std::uint8_t node = 16;
  std::map<std::pair<std::uint16_t, std::uint8_t>, std::vector<std::uint8_t>> od;
  bool silent = false;
  bool break_toggle = false;
  std::uint16_t echo_index_offset = 0;  // answers naming another index than asked (a broken echo)
  int indicated_size_offset = 0;        // a segmented upload indicates its size off by this many bytes
  // transfer state
  std::pair<std::uint16_t, std::uint8_t> at{};
  std::vector<std::uint8_t> buffer;
  std::size_t offset = 0;
  int toggle = 0;
  std::vector<CanFrame> received;

  CanFrame reply(std::uint8_t cs) const {
    CanFrame f;
    f.id = canopen::sdo_response_cob_id(node);
    f.dlc = 8;
    f.data[0] = cs;
    const std::uint16_t index = static_cast<std::uint16_t>(at.first + echo_index_offset);
    f.data[1] = static_cast<std::uint8_t>(index & 0xFF);
    f.data[2] = static_cast<std::uint8_t>(index >> 8);
    f.data[3] = at.second;
    return f;
  }
  CanFrame abort(std::uint32_t code) const {
    CanFrame f = reply(0x80);
    canopen::put_u32(f, 4, code);
    return f;
  }

  // The answer to one request, if any.
  bool answer(const CanFrame& q, CanFrame& out) {
    received.push_back(q);
    if (silent || q.id != canopen::sdo_request_cob_id(node)) return false;
    const std::uint8_t cs = q.data[0];
    if (cs == 0x80) return false;  // the client aborted
    const int ccs = cs >> 5;
    if (ccs == 2) {  // initiate upload
      at = {canopen::get_u16(q, 1), q.data[3]};
      const auto it = od.find(at);
      if (it == od.end()) return out = abort(0x06020000), true;
      buffer = it->second;
      if (buffer.size() <= 4) {
        out = reply(static_cast<std::uint8_t>(0x43 | ((4 - buffer.size()) << 2)));
        std::memcpy(&out.data[4], buffer.data(), buffer.size());
      } else {
        out = reply(0x41);
        canopen::put_u32(out, 4, static_cast<std::uint32_t>(static_cast<int>(buffer.size()) + indicated_size_offset));
        offset = 0;
        toggle = 0;
      }
      return true;
    }
    if (ccs == 3) {  // upload segment
      const int t = (cs >> 4) & 1;
      if (t != toggle) return out = abort(0x05030000), true;  // the client must alternate it (CiA 301)
      toggle ^= 1;
      const std::size_t n = std::min<std::size_t>(7, buffer.size() - offset);
      const bool last = offset + n == buffer.size();
      out = CanFrame{};
      out.id = canopen::sdo_response_cob_id(node);
      out.dlc = 8;
      out.data[0] = static_cast<std::uint8_t>(((break_toggle ? 1 - t : t) << 4) | ((7 - n) << 1) | (last ? 1 : 0));
      std::memcpy(&out.data[1], buffer.data() + offset, n);
      offset += n;
      return true;
    }
    if (ccs == 1) {  // initiate download
      at = {canopen::get_u16(q, 1), q.data[3]};
      if (!od.count(at)) return out = abort(0x06020000), true;
      if (cs & 0x02) {  // expedited
        const std::size_t n = (cs & 0x01) ? 4 - ((cs >> 2) & 3) : 4;
        od[at].assign(&q.data[4], &q.data[4] + n);
      } else {
        buffer.clear();
        toggle = 0;
      }
      out = reply(0x60);
      return true;
    }
    if (ccs == 0) {  // download segment
      const int t = (cs >> 4) & 1;
      if (t != toggle) return out = abort(0x05030000), true;
      toggle ^= 1;
      const std::size_t n = 7 - ((cs >> 1) & 7);
      buffer.insert(buffer.end(), &q.data[1], &q.data[1] + n);
      if (cs & 0x01) od[at] = buffer;
      out = CanFrame{};
      out.id = canopen::sdo_response_cob_id(node);
      out.dlc = 8;
      out.data[0] = static_cast<std::uint8_t>(0x20 | (t << 4));
      return true;
    }
    return false;
  }
};

// Runs the transfer to its end, one request per tick of `period`.
int run(SdoClient& c, Server& s, double period = 1e-3, int max_ticks = 100) {
  for (int k = 0; k < max_ticks; ++k) {
    const double t = k * period;
    Frames out;
    c.poll(t, out);
    for (const CanFrame& q : out) {
      CanFrame a;
      if (s.answer(q, a)) c.on_frame(a);
    }
    if (!c.busy()) return k;
  }
  return -1;
}

}  // namespace

TEST_CASE("SdoClient: expedited upload and download") {
  Server s;
  s.od[{0x1000, 0}] = {0x98, 0x01, 0x00, 0x00};
  s.od[{0x1017, 0}] = {0x00, 0x00};
  SdoClient c;
  c.upload(16, 0x1000, 0, 0.1);
  run(c, s);
  REQUIRE(c.state() == SdoClient::State::kDone);
  CHECK(c.size() == 4);
  CHECK(c.value_u32() == 0x198);
  CHECK(s.received[0].data[0] == 0x40);
  c.download_u32(16, 0x1017, 0, 50, 2, 0.1);
  run(c, s);
  REQUIRE(c.state() == SdoClient::State::kDone);
  CHECK(s.od[{0x1017, 0}] == std::vector<std::uint8_t>{50, 0});
  CHECK(s.received.back().data[0] == 0x2B);  // expedited, 2 bytes indicated
}

TEST_CASE("SdoClient: segmented upload and download of 20 bytes") {
  Server s;
  const std::string name = "ehservo rig valve 01";
  s.od[{0x1008, 0}] = std::vector<std::uint8_t>(name.begin(), name.end());
  SdoClient c;
  c.upload(16, 0x1008, 0, 0.1);
  run(c, s);
  REQUIRE(c.state() == SdoClient::State::kDone);
  CHECK(std::string(reinterpret_cast<const char*>(c.data()), c.size()) == name);
  s.od[{0x2100, 0}] = {};
  const std::string text = "twenty bytes of data";
  c.download(16, 0x2100, 0, reinterpret_cast<const std::uint8_t*>(text.data()), text.size(), 0.1);
  run(c, s);
  REQUIRE(c.state() == SdoClient::State::kDone);
  CHECK(s.od[{0x2100, 0}] == std::vector<std::uint8_t>(text.begin(), text.end()));
}

TEST_CASE("SdoClient: the server's abort ends the transfer with its code, named") {
  Server s;
  SdoClient c;
  c.upload(16, 0x1234, 5, 0.1);
  run(c, s);
  CHECK(c.state() == SdoClient::State::kAborted);
  CHECK(c.abort_code() == 0x06020000);
  CHECK(std::string(canopen::sdo_abort_name(c.abort_code())) == "object does not exist in the object dictionary");
  CHECK(std::string(canopen::sdo_abort_name(0x12345678)) == "unknown abort code");
}

TEST_CASE("SdoClient: a silent server times out after the timeout, and the client sends the abort") {
  Server s;
  s.silent = true;
  SdoClient c;
  c.upload(16, 0x1000, 0, 0.0105);
  const int ticks = run(c, s);
  CHECK(c.state() == SdoClient::State::kTimedOut);
  CHECK(c.abort_code() == 0x05040000);
  CHECK(ticks == 11);  // sent at t = 0, timed out at the first tick with t > 10.5 ms
  const CanFrame& last = s.received.back();
  CHECK(last.data[0] == 0x80);
  CHECK(canopen::get_u32(last, 4) == 0x05040000);
}

TEST_CASE("SdoClient: a server that does not alternate the toggle bit is aborted") {
  Server s;
  s.od[{0x1008, 0}] = std::vector<std::uint8_t>(12, 'x');
  s.break_toggle = true;
  SdoClient c;
  c.upload(16, 0x1008, 0, 0.1);
  run(c, s);
  CHECK(c.state() == SdoClient::State::kAborted);
  CHECK(c.abort_code() == 0x05030000);
  Frames out;
  c.poll(1.0, out);  // the abort it owes the server
  REQUIRE(out.size() == 1);
  CHECK(out[0].data[0] == 0x80);
  CHECK(canopen::get_u32(out[0], 4) == 0x05030000);
}

TEST_CASE("SdoClient: frames of other nodes, and answers no request asked for, are not consumed") {
  SdoClient c;
  CanFrame f;
  f.id = canopen::sdo_response_cob_id(16);
  f.dlc = 8;
  CHECK_FALSE(c.on_frame(f));  // idle
  c.upload(16, 0x1000, 0, 0.1);
  CHECK_FALSE(c.on_frame(f));  // its request has not gone out yet
  Frames out;
  c.poll(0.0, out);
  f.id = canopen::sdo_response_cob_id(17);
  CHECK_FALSE(c.on_frame(f));
  CHECK(c.busy());
}

TEST_CASE("SdoClient: each download size gets its own command byte, 0 bytes segmented") {
  // CiA 301 §7.2.4.3.3: expedited with the size indicated carries 1-4 bytes (n = 4 - size in bits 2-3);
  // 0 bytes cannot be said that way (0x23 | 4 << 2 would be 0x33, a command specifier of 1 with bit 4
  // set): a segmented download of size 0, whose one segment carries no data.
  const std::uint8_t expected[] = {0x21, 0x2F, 0x2B, 0x27, 0x23, 0x21, 0x21, 0x21, 0x21};
  for (std::size_t n = 0; n <= 8; ++n) {
    CAPTURE(n);
    Server s;
    s.od[{0x2100, 0}] = {0xEE};
    std::uint8_t bytes[8];
    for (std::size_t i = 0; i < n; ++i) bytes[i] = static_cast<std::uint8_t>(0xA0 + i);
    SdoClient c;
    c.download(16, 0x2100, 0, bytes, n, 0.1);
    run(c, s);
    REQUIRE(c.state() == SdoClient::State::kDone);
    REQUIRE(!s.received.empty());
    CHECK(s.received[0].data[0] == expected[n]);
    CHECK(s.od[{0x2100, 0}] == std::vector<std::uint8_t>(bytes, bytes + n));
    if (n == 0) {
      REQUIRE(s.received.size() == 2);
      CHECK(canopen::get_u32(s.received[0], 4) == 0);  // size indicated: 0
      CHECK(s.received[1].data[0] == 0x0F);            // the last segment, toggle 0, 7 bytes unused
    }
  }
}

TEST_CASE("SdoClient: an answer that echoes another object is not this transfer's answer: it times out") {
  Server s;
  s.od[{0x1017, 0}] = {0x00, 0x00};
  s.echo_index_offset = 1;  // answers 0x1018 to a request for 0x1017
  for (const bool upload : {true, false}) {
    CAPTURE(upload);
    SdoClient c;
    if (upload)
      c.upload(16, 0x1017, 0, 0.01);
    else
      c.download_u32(16, 0x1017, 0, 50, 2, 0.01);
    run(c, s);
    CHECK(c.state() == SdoClient::State::kTimedOut);  // never taken for its answer
    CHECK(s.received.back().data[0] == 0x80);  // the abort for the timeout, naming its own object
    CHECK(canopen::get_u16(s.received.back(), 1) == 0x1017);
  }
}

TEST_CASE("SdoClient: a server abort naming another object is not this transfer's: the real answer still counts") {
  Server s;
  s.od[{0x1017, 0}] = {0x32, 0x00};
  SdoClient c;
  c.upload(16, 0x1017, 0, 0.1);
  Frames out;
  c.poll(0.0, out);
  REQUIRE(out.size() == 1);
  CanFrame stray;  // an abort of 0x1016.1, left from another transfer (a previous master's, say)
  stray.id = canopen::sdo_response_cob_id(16);
  stray.dlc = 8;
  stray.data[0] = 0x80;
  stray.data[1] = 0x16;
  stray.data[2] = 0x10;
  stray.data[3] = 0x01;
  canopen::put_u32(stray, 4, 0x08000022);
  CHECK_FALSE(c.on_frame(stray));
  CHECK(c.busy());
  CanFrame answer;
  REQUIRE(s.answer(out[0], answer));
  CHECK(c.on_frame(answer));
  REQUIRE(c.state() == SdoClient::State::kDone);
  CHECK(c.value_u32() == 0x32);
  stray.data[1] = 0x17;  // the same abort naming this transfer's object ends it
  stray.data[2] = 0x10;
  stray.data[3] = 0x00;
  c.upload(16, 0x1017, 0, 0.1);
  out.clear();
  c.poll(0.0, out);
  CHECK(c.on_frame(stray));
  CHECK(c.state() == SdoClient::State::kAborted);
  CHECK(c.abort_code() == 0x08000022);
}

TEST_CASE("SdoClient: a segmented upload whose bytes do not add up to the indicated size is aborted") {
  const std::string name = "ehservo rig valve 01";  // 20 bytes: three segments
  for (const int off : {-1, +1, -7, +7}) {
    CAPTURE(off);
    Server s;
    s.od[{0x1008, 0}] = std::vector<std::uint8_t>(name.begin(), name.end());
    s.indicated_size_offset = off;
    SdoClient c;
    c.upload(16, 0x1008, 0, 0.1);
    run(c, s);
    CHECK(c.state() == SdoClient::State::kAborted);
    // indicated fewer than sent: too high; more than sent: too low (CiA 301 table 22)
    CHECK(c.abort_code() == (off < 0 ? 0x06070012u : 0x06070013u));
  }
  Server s;
  s.od[{0x1008, 0}] = std::vector<std::uint8_t>(40, 'x');  // indicates more than the client can hold
  SdoClient c;
  c.upload(16, 0x1008, 0, 0.1);
  run(c, s);
  CHECK(c.state() == SdoClient::State::kAborted);
  CHECK(c.abort_code() == 0x05040005);
  CHECK(s.received.size() == 1);  // refused at the initiate response, before any segment
}
