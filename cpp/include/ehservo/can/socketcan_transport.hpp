// CanTransport on a Linux SocketCAN raw socket. Setup (open) may fail and
// says why; read()/write() are non-blocking system calls, nothing else.
#pragma once

#include <fcntl.h>
#include <linux/can.h>
#include <linux/can/error.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <net/if_arp.h>
#include <poll.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <string>
#include <vector>

#include "ehservo/can/can_transport.hpp"

namespace ehservo {

// A network interface as the kernel sees it now, by name: asked on a local
// socket, so it answers on a kernel without CAN support too (and in a
// unit whose address families are AF_UNIX and AF_CAN only).
struct LinkState {
  enum class Kind { kAbsent, kNotCan, kDown, kUp, kInvalid, kUnknown };
  Kind kind = Kind::kUnknown;
  std::string detail;  // what is wrong, for a message naming the link
};

inline LinkState link_state(const std::string& iface) {
  using Kind = LinkState::Kind;
  if (iface.empty() || iface.size() >= IFNAMSIZ) return {Kind::kInvalid, "not a valid interface name"};
  const int fd = ::socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return {Kind::kUnknown, "socket(AF_UNIX): " + std::string(std::strerror(errno))};
  ifreq ifr{};
  std::strncpy(ifr.ifr_name, iface.c_str(), IFNAMSIZ - 1);
  LinkState out;
  if (::ioctl(fd, SIOCGIFHWADDR, &ifr) < 0)
    out = errno == ENODEV ? LinkState{Kind::kAbsent, "absent"}
                          : LinkState{Kind::kUnknown, "SIOCGIFHWADDR: " + std::string(std::strerror(errno))};
  else if (ifr.ifr_hwaddr.sa_family != ARPHRD_CAN)
    out = {Kind::kNotCan, "not a CAN interface (hardware type " + std::to_string(ifr.ifr_hwaddr.sa_family) + ")"};
  else if (::ioctl(fd, SIOCGIFFLAGS, &ifr) < 0)
    out = {Kind::kUnknown, "SIOCGIFFLAGS: " + std::string(std::strerror(errno))};
  else
    out = (ifr.ifr_flags & IFF_UP) ? LinkState{Kind::kUp, "up"} : LinkState{Kind::kDown, "down"};
  ::close(fd);
  return out;
}

inline std::string no_can_socket(int err) {
  return "socket(PF_CAN, SOCK_RAW, CAN_RAW): " + std::string(std::strerror(err)) + " (does this kernel have CAN support?)";
}

// Empty if this kernel makes CAN_RAW sockets, else why not.
inline std::string can_support() {
  const int fd = ::socket(PF_CAN, SOCK_RAW | SOCK_CLOEXEC, CAN_RAW);
  if (fd < 0) return no_can_socket(errno);
  ::close(fd);
  return {};
}

// What stands in the way of a link that is not up, for the message naming it;
// an absent one on a kernel without CAN says that too.
inline std::string link_problem(const std::string& iface, const LinkState& s) {
  if (s.kind == LinkState::Kind::kDown)
    return "the link is down: bring it up at the rig's bitrate first (ip link set " + iface +
           " up type can bitrate <bus.bitrate_bit_s>)";
  if (s.kind == LinkState::Kind::kAbsent) {
    const std::string why = can_support();
    if (!why.empty()) return s.detail + "; " + why;
  }
  return s.detail;
}

class SocketCanTransport final : public CanTransport {
 public:
  SocketCanTransport() = default;
  SocketCanTransport(const SocketCanTransport&) = delete;
  SocketCanTransport& operator=(const SocketCanTransport&) = delete;
  ~SocketCanTransport() override {
    if (fd_ >= 0) ::close(fd_);
  }

  // Opens `iface` with a receive filter of exactly `ids` (11-bit) plus error
  // frames (bus-off, controller problems, bus errors). Returns an empty
  // string on success, else what failed.
  std::string open(const std::string& iface, const std::vector<std::uint32_t>& ids) {
    fd_ = ::socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (fd_ < 0) return no_can_socket(errno);
    if (iface.size() >= IFNAMSIZ) return "interface name too long: " + iface;
    ifreq ifr{};
    std::strncpy(ifr.ifr_name, iface.c_str(), IFNAMSIZ - 1);
    if (::ioctl(fd_, SIOCGIFINDEX, &ifr) < 0) return "no CAN interface '" + iface + "': " + std::strerror(errno);
    // A link that is down accepts the bind and then refuses every frame:
    // say so now, not as a transport fault in the first period.
    const LinkState link = link_state(iface);
    if (link.kind != LinkState::Kind::kUp) return link_problem(iface, link);
    std::vector<can_filter> filters;
    for (std::uint32_t id : ids) filters.push_back({id, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG});
    if (::setsockopt(fd_, SOL_CAN_RAW, CAN_RAW_FILTER, filters.data(),
                     static_cast<socklen_t>(filters.size() * sizeof(can_filter))) < 0)
      return "CAN_RAW_FILTER: " + std::string(std::strerror(errno));
    const can_err_mask_t errors = CAN_ERR_BUSOFF | CAN_ERR_CRTL | CAN_ERR_BUSERROR | CAN_ERR_PROT;
    if (::setsockopt(fd_, SOL_CAN_RAW, CAN_RAW_ERR_FILTER, &errors, sizeof errors) < 0)
      return "CAN_RAW_ERR_FILTER: " + std::string(std::strerror(errno));
    sockaddr_can addr{};
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (::bind(fd_, reinterpret_cast<sockaddr*>(&addr), sizeof addr) < 0)
      return "bind to " + iface + ": " + std::strerror(errno);
    if (::fcntl(fd_, F_SETFL, O_NONBLOCK) < 0) return "O_NONBLOCK: " + std::string(std::strerror(errno));
    return {};
  }

  TransportStatus read(CanFrame& out) noexcept override {
    can_frame f;
    const ssize_t n = ::recv(fd_, &f, sizeof f, MSG_DONTWAIT);
    if (n < 0) return (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) ? TransportStatus::kEmpty
                                                                                    : TransportStatus::kError;
    if (n != static_cast<ssize_t>(sizeof f)) return TransportStatus::kEmpty;
    out = CanFrame{};
    out.error = (f.can_id & CAN_ERR_FLAG) != 0;
    out.extended = (f.can_id & CAN_EFF_FLAG) != 0;
    out.remote = (f.can_id & CAN_RTR_FLAG) != 0;
    out.id = f.can_id & (out.error ? CAN_ERR_MASK : (out.extended ? CAN_EFF_MASK : CAN_SFF_MASK));
    out.dlc = f.can_dlc > 8 ? 8 : f.can_dlc;
    std::memcpy(out.data.data(), f.data, 8);
    return TransportStatus::kOk;
  }

  bool wait_writable(int timeout_ms) noexcept override {
    pollfd p{fd_, POLLOUT, 0};
    int n;
    while ((n = ::poll(&p, 1, timeout_ms)) < 0 && errno == EINTR) {
    }
    return n > 0 && (p.revents & POLLOUT);
  }

  TransportStatus write(const CanFrame& in) noexcept override {
    can_frame f{};
    f.can_id = in.id | (in.extended ? CAN_EFF_FLAG : 0U) | (in.remote ? CAN_RTR_FLAG : 0U);
    f.can_dlc = in.dlc;
    std::memcpy(f.data, in.data.data(), 8);
    const ssize_t n = ::send(fd_, &f, sizeof f, MSG_DONTWAIT);
    if (n == static_cast<ssize_t>(sizeof f)) return TransportStatus::kOk;
    return (errno == ENOBUFS || errno == EAGAIN) ? TransportStatus::kBusy : TransportStatus::kError;
  }

 private:
  int fd_ = -1;
};

}  // namespace ehservo
