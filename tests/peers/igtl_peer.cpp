// A BRP peer built on the REFERENCE OpenIGTLink C++ library (Debian's libopenigtlink-dev 1.11,
// OpenIGTLink protocol 2, header version 1), for ctbot's interoperability tests
// (tests/net/test_reference_igtl.py). Build:
//
//   g++ -O1 -std=c++17 -I/usr/include/openigtlink tests/peers/igtl_peer.cpp -lOpenIGTLink -pthread -o igtl_peer
//
// Modes
//
//   igtl_peer nav HOST PORT [--v2] [--script FILE] [--timeout S] [--linger-ms MS]
//       Plays a navigation (3D Slicer OpenIGTLinkIF / ProstateBRP) against a BRP robot. The
//       script (FILE, or stdin) has one command a line ('#' starts a comment):
//         CMD TEXT                 STRING CMD_<id> TEXT (<id> = 0001, 0002, ...)
//         CLB m00 m01 ... m23      TRANSFORM CLB_<id>, the first three rows of the 4x4, row by row
//         TGT m00 m01 ... m23      TRANSFORM TGT_<id>
//         GET_TRANS DEVICE         igtl::GetTransformMessage (type "GET_TRANS")
//         GET_STATUS DEVICE        igtl::GetStatusMessage
//         WAIT TYPE DEVICE [CODE]  wait for the first not yet matched message of that type ('*': any)
//                                  and device received since the last send; with CODE, a STATUS
//                                  of another code is an error (exit 4)
//         MOVE [SECONDS]           keepalive on, CMD MOVE_TO_TARGET, wait for STATUS MOVE_TO_TARGET
//                                  (any code), keepalive off
//         META KEY VALUE           (--v2 only) metadata for the next message sent
//         KEEPALIVE on|off         GET_STATUS KEEPALIVE every 40 ms (the robot halts after 250 ms
//                                  of silence during a motion)
//         SLEEP MS
//       --v2: every message goes out with header version 2 (OpenIGTLink 3 framing: 12-byte
//       extended header, content packed by the library's message class, metadata only after META,
//       CRC-64 over the whole body), with message ids 1001, 1002, ... in script order
//       (keepalives: 50001, ...).
//
//   igtl_peer robot PORT       (PORT 0: any free port; prints "igtl_peer robot listening on
//       127.0.0.1:PORT" first) a minimal BRP robot on igtl::ServerSocket: ACK_ + STATUS for every
//       CMD_, TRANSFORM ACK_ + STATUS CALIBRATION/TARGET (+ REACHABLE_TARGET) for CLB_/TGT_,
//       STATUS for GET_STATUS, TRANSFORM CURRENT_POSITION for GET_TRANS/GET_TRANSFOR,
//       STATUS MOVE_TO_TARGET 1 ~100 ms after the ACK of MOVE_TO_TARGET. Answers go out in the
//       header version of the message answered, with its message id.
//
// Output: one JSON line on stdout per RECEIVED message:
//   {"type", "device", "header_version", "message_id", "body_size", "crc_ok",
//    "matrix" (TRANSFORM, 4x4 rows; null if the body is empty), "text" (STRING),
//    "code", "subcode", "error_name", "status" (STATUS), "metadata" (v2, if any),
//    "skipped" (unknown type or malformed: body discarded)}
// Sent messages are logged as JSON lines on stderr ({"tx": TYPE, "device", "message_id"}).
// Exit: 0 ok, 2 usage / connection error, 3 WAIT timed out, 4 WAIT got another code,
//       5 connection closed while waiting.

#include <igtlClientSocket.h>
#include <igtlMessageHeader.h>
#include <igtlOSUtil.h>
#include <igtlServerSocket.h>
#include <igtlStatusMessage.h>
#include <igtlStringMessage.h>
#include <igtlTimeStamp.h>
#include <igtlTransformMessage.h>
#include <igtl_header.h>
#include <igtl_util.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <csignal>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iostream>
#include <mutex>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

namespace {

const uint64_t MAX_BODY = 1u << 20;

// ------------------------------------------------------------------ JSON output

std::string json_str(const std::string& s) {
  std::string o = "\"";
  for (unsigned char c : s) {
    switch (c) {
      case '"': o += "\\\""; break;
      case '\\': o += "\\\\"; break;
      case '\n': o += "\\n"; break;
      case '\r': o += "\\r"; break;
      case '\t': o += "\\t"; break;
      default:
        if (c < 0x20) {
          char b[8];
          snprintf(b, sizeof b, "\\u%04x", c);
          o += b;
        } else {
          o += static_cast<char>(c);
        }
    }
  }
  return o + "\"";
}

std::string json_num(double v) {
  char b[40];
  snprintf(b, sizeof b, "%.9g", v);
  return b;
}

std::mutex out_mutex;

void emit(FILE* f, const std::string& line) {
  std::lock_guard<std::mutex> g(out_mutex);
  fputs(line.c_str(), f);
  fputc('\n', f);
  fflush(f);
}

// ------------------------------------------------------------------ received messages

struct Rx {
  std::string type, device;
  int header_version = 1;
  uint32_t message_id = 0;
  uint64_t body_size = 0;
  bool crc_ok = true;
  bool skipped = false;
  bool has_matrix = false;
  igtl::Matrix4x4 m;
  bool is_string = false;
  std::string text;
  bool is_status = false;
  int code = 0;
  long long subcode = 0;
  std::string error_name, status;
  std::vector<std::pair<std::string, std::string>> metadata;  // header version 2
};

using Meta = std::vector<std::pair<std::string, std::string>>;

std::string to_json(const Rx& r) {
  std::ostringstream o;
  o << "{\"type\":" << json_str(r.type) << ",\"device\":" << json_str(r.device)
    << ",\"header_version\":" << r.header_version << ",\"message_id\":" << r.message_id
    << ",\"body_size\":" << r.body_size << ",\"crc_ok\":" << (r.crc_ok ? "true" : "false");
  if (r.type == "TRANSFORM") {
    o << ",\"matrix\":";
    if (!r.has_matrix) {
      o << "null";
    } else {
      o << "[";
      for (int i = 0; i < 4; ++i) {
        o << (i ? ",[" : "[");
        for (int j = 0; j < 4; ++j) o << (j ? "," : "") << json_num(r.m[i][j]);
        o << "]";
      }
      o << "]";
    }
  }
  if (r.is_string) o << ",\"text\":" << json_str(r.text);
  if (r.is_status)
    o << ",\"code\":" << r.code << ",\"subcode\":" << r.subcode << ",\"error_name\":" << json_str(r.error_name)
      << ",\"status\":" << json_str(r.status);
  if (!r.metadata.empty()) {
    o << ",\"metadata\":{";
    for (size_t i = 0; i < r.metadata.size(); ++i)
      o << (i ? "," : "") << json_str(r.metadata[i].first) << ":" << json_str(r.metadata[i].second);
    o << "}";
  }
  if (r.skipped) o << ",\"skipped\":true";
  o << "}";
  return o.str();
}

uint16_t be16(const unsigned char* p) { return static_cast<uint16_t>(p[0] << 8 | p[1]); }
uint32_t be32(const unsigned char* p) {
  return static_cast<uint32_t>(p[0]) << 24 | static_cast<uint32_t>(p[1]) << 16 | static_cast<uint32_t>(p[2]) << 8 | p[3];
}
void put16(unsigned char* p, uint16_t v) { p[0] = v >> 8; p[1] = v & 0xFF; }
void put32(unsigned char* p, uint32_t v) { p[0] = v >> 24; p[1] = (v >> 16) & 0xFF; p[2] = (v >> 8) & 0xFF; p[3] = v & 0xFF; }

std::string fixed_str(const char* s, size_t n) { return std::string(s, strnlen(s, n)); }

// Unpack one message's content with the library's classes. `msg` has its header set (by
// SetMessageHeader) and its body filled; `crccheck` as in MessageBase::Unpack.
void unpack_known(const std::string& type, igtl::MessageBase* msg, Rx& r) {
  int c = msg->Unpack(1);
  r.crc_ok = (c & igtl::MessageHeader::UNPACK_BODY) != 0;
  if (!r.crc_ok) return;
  if (type == "TRANSFORM") {
    static_cast<igtl::TransformMessage*>(msg)->GetMatrix(r.m);
    r.has_matrix = true;
  } else if (type == "STRING") {
    r.is_string = true;
    r.text = static_cast<igtl::StringMessage*>(msg)->GetString();
  } else if (type == "STATUS") {
    auto* s = static_cast<igtl::StatusMessage*>(msg);
    r.is_status = true;
    r.code = s->GetCode();
    r.subcode = s->GetSubCode();
    r.error_name = fixed_str(s->GetErrorName(), 20);
    r.status = s->GetStatusString() ? s->GetStatusString() : "";
  }
}

igtl::MessageBase::Pointer new_known(const std::string& type) {
  if (type == "TRANSFORM") return igtl::TransformMessage::New().GetPointer();
  if (type == "STRING") return igtl::StringMessage::New().GetPointer();
  if (type == "STATUS") return igtl::StatusMessage::New().GetPointer();
  return nullptr;
}

bool known_size_ok(const std::string& type, uint64_t n) {
  if (type == "TRANSFORM") return n == 48;  // IGTL_TRANSFORM_SIZE; an empty body is "no data"
  if (type == "STRING") return n >= 4;
  if (type == "STATUS") return n >= 30;
  return false;
}

// Receive one message. Returns false when the connection is closed (or the stream is unusable).
bool receive(igtl::Socket* sock, Rx& r) {
  igtl::MessageHeader::Pointer hdr = igtl::MessageHeader::New();
  hdr->InitPack();
  int n = sock->Receive(hdr->GetPackPointer(), hdr->GetPackSize());
  if (n != hdr->GetPackSize()) return false;
  auto* raw = static_cast<unsigned char*>(hdr->GetPackPointer());
  r.header_version = be16(raw);
  if (r.header_version == 1) {
    // The library's own path: MessageHeader::Unpack, then the message class or Skip.
    hdr->Unpack();
    r.type = hdr->GetDeviceType();
    r.device = hdr->GetDeviceName();
    r.body_size = static_cast<uint64_t>(hdr->GetBodySizeToRead());
    if (r.body_size > MAX_BODY) return false;
    igtl::MessageBase::Pointer msg = new_known(r.type);
    if (!msg.IsNull() && r.body_size == 0) return true;  // e.g. an empty TRANSFORM: printed as "matrix": null
    if (msg.IsNull() || !known_size_ok(r.type, r.body_size)) {  // unknown type (or malformed): skip the body
      r.skipped = r.body_size > 0;  // (a query such as GET_STATUS has no body: nothing to skip)
      if (r.body_size) sock->Skip(static_cast<int>(r.body_size), 1);
      return true;
    }
    msg->SetMessageHeader(hdr);
    msg->AllocatePack();
    if (sock->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize()) != msg->GetPackBodySize()) return false;
    unpack_known(r.type, msg, r);
    return true;
  }
  if (r.header_version != 2) return false;
  // Header version 2 (OpenIGTLink 3): the 1.11 library cannot parse it; do it with its primitives.
  igtl_header h;
  memcpy(&h, raw, IGTL_HEADER_SIZE);
  igtl_header_convert_byte_order(&h);
  r.type = fixed_str(h.name, IGTL_HEADER_TYPE_SIZE);
  r.device = fixed_str(h.device_name, IGTL_HEADER_NAME_SIZE);
  r.body_size = h.body_size;
  if (h.body_size > MAX_BODY) return false;
  std::vector<unsigned char> body(h.body_size);
  if (h.body_size && sock->Receive(body.data(), static_cast<int>(h.body_size)) != static_cast<int>(h.body_size))
    return false;
  r.crc_ok = crc64(body.data(), h.body_size, 0) == h.crc;
  if (!r.crc_ok || h.body_size < 12) { r.skipped = true; return true; }
  uint16_t ext = be16(&body[0]), mhs = be16(&body[2]);
  uint32_t ms = be32(&body[4]);
  r.message_id = be32(&body[8]);
  if (ext < 12 || static_cast<uint64_t>(ext) + mhs + ms > h.body_size) { r.skipped = true; return true; }
  uint64_t clen = h.body_size - ext - mhs - ms;
  if (mhs >= 2) {  // metadata: uint16 count, count x (uint16 key size, uint16 encoding, uint32 value size), then data
    const unsigned char* mh = &body[ext + clen];
    const unsigned char* mb = mh + mhs;
    uint16_t count = be16(mh);
    uint64_t off = 0;
    if (mhs != 2u + 8u * count) { r.skipped = true; return true; }
    for (uint16_t i = 0; i < count; ++i) {
      uint16_t ks = be16(mh + 2 + 8 * i);
      uint32_t vs = be32(mh + 2 + 8 * i + 4);
      if (off + ks + vs > ms) { r.skipped = true; return true; }
      r.metadata.emplace_back(std::string(reinterpret_cast<const char*>(mb + off), ks),
                              std::string(reinterpret_cast<const char*>(mb + off + ks), vs));
      off += ks + vs;
    }
  }
  igtl::MessageBase::Pointer msg = new_known(r.type);
  if (!msg.IsNull() && clen == 0) return true;  // empty content
  if (msg.IsNull() || !known_size_ok(r.type, clen)) {
    r.skipped = clen > 0;
    return true;
  }
  // Hand the content to the library class under a version-1 header of the content alone.
  igtl_header h1 = h;
  h1.version = 1;
  h1.body_size = clen;
  h1.crc = crc64(&body[ext], clen, 0);
  igtl_header_convert_byte_order(&h1);
  igtl::MessageHeader::Pointer hdr1 = igtl::MessageHeader::New();
  hdr1->InitPack();
  memcpy(hdr1->GetPackPointer(), &h1, IGTL_HEADER_SIZE);
  hdr1->Unpack();
  msg->SetMessageHeader(hdr1);
  msg->AllocatePack();
  memcpy(msg->GetPackBodyPointer(), &body[ext], clen);
  unpack_known(r.type, msg, r);
  return true;
}

// ------------------------------------------------------------------ sending

std::mutex send_mutex;

void stamp(igtl::MessageBase* m) {
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  ts->GetTime();
  m->SetTimeStamp(ts);
}

bool send(igtl::Socket* sock, igtl::MessageBase* m, int version, uint32_t message_id, const Meta& meta = Meta()) {
  stamp(m);
  m->Pack();
  std::vector<unsigned char> wire;
  if (version == 1) {
    auto* p = static_cast<unsigned char*>(m->GetPackPointer());
    wire.assign(p, p + m->GetPackSize());
  } else {
    // OpenIGTLink 3 framing around the content the library packed: extended header, content,
    // metadata (if any); then the library's header with version 2, the new size and CRC.
    int clen = m->GetPackBodySize();
    auto* content = static_cast<unsigned char*>(m->GetPackBodyPointer());
    std::vector<unsigned char> mh, mb;
    if (!meta.empty()) {
      mh.resize(2 + 8 * meta.size());
      put16(&mh[0], static_cast<uint16_t>(meta.size()));
      for (size_t i = 0; i < meta.size(); ++i) {
        put16(&mh[2 + 8 * i], static_cast<uint16_t>(meta[i].first.size()));
        put16(&mh[2 + 8 * i + 2], 3);  // US-ASCII
        put32(&mh[2 + 8 * i + 4], static_cast<uint32_t>(meta[i].second.size()));
        mb.insert(mb.end(), meta[i].first.begin(), meta[i].first.end());
        mb.insert(mb.end(), meta[i].second.begin(), meta[i].second.end());
      }
    }
    std::vector<unsigned char> body(12 + clen);
    put16(&body[0], 12);
    put16(&body[2], static_cast<uint16_t>(mh.size()));
    put32(&body[4], static_cast<uint32_t>(mb.size()));
    put32(&body[8], message_id);
    if (clen) memcpy(&body[12], content, clen);
    body.insert(body.end(), mh.begin(), mh.end());
    body.insert(body.end(), mb.begin(), mb.end());
    igtl_header h;
    memcpy(&h, m->GetPackPointer(), IGTL_HEADER_SIZE);
    igtl_header_convert_byte_order(&h);
    h.version = 2;
    h.body_size = body.size();
    h.crc = crc64(body.data(), body.size(), 0);
    igtl_header_convert_byte_order(&h);
    wire.resize(IGTL_HEADER_SIZE);
    memcpy(wire.data(), &h, IGTL_HEADER_SIZE);
    wire.insert(wire.end(), body.begin(), body.end());
  }
  int ok;
  {
    std::lock_guard<std::mutex> g(send_mutex);
    ok = sock->Send(wire.data(), static_cast<int>(wire.size()));
  }
  std::ostringstream o;
  o << "{\"tx\":" << json_str(m->GetDeviceType()) << ",\"device\":" << json_str(m->GetDeviceName())
    << ",\"header_version\":" << version << ",\"message_id\":" << (version == 2 ? message_id : 0) << "}";
  emit(stderr, o.str());
  return ok == 1;
}

igtl::StringMessage::Pointer string_msg(const std::string& dev, const std::string& text) {
  igtl::StringMessage::Pointer s = igtl::StringMessage::New();
  s->SetDeviceName(dev.c_str());
  s->SetString(text.c_str());
  return s;
}

igtl::TransformMessage::Pointer transform_msg(const std::string& dev, igtl::Matrix4x4& m) {
  igtl::TransformMessage::Pointer t = igtl::TransformMessage::New();
  t->SetDeviceName(dev.c_str());
  t->SetMatrix(m);
  return t;
}

igtl::StatusMessage::Pointer status_msg(const std::string& dev, int code, const std::string& text) {
  igtl::StatusMessage::Pointer s = igtl::StatusMessage::New();
  s->SetDeviceName(dev.c_str());
  s->SetCode(code);
  s->SetSubCode(0);
  s->SetErrorName(code == igtl::StatusMessage::STATUS_OK ? "OK" : "NOT_FOUND");
  s->SetStatusString(text.c_str());
  return s;
}

void identity(igtl::Matrix4x4& m) {
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) m[i][j] = i == j ? 1.0f : 0.0f;
}

// ------------------------------------------------------------------ nav mode

struct Nav {
  igtl::ClientSocket::Pointer sock;
  int version = 1;
  uint32_t next_mid = 1001, next_keepalive_mid = 50001;
  int next_qid = 1;
  double timeout_s = 10.0;
  std::mutex mu;
  std::condition_variable cv;
  std::vector<Rx> rx;
  std::vector<bool> used;
  size_t mark = 0;  // WAIT looks at messages received after the last send
  bool closed = false;
  std::atomic<bool> keepalive{false}, quit{false};
  Meta next_meta;  // metadata for the next script message (META)

  void reader() {
    while (true) {
      Rx r;
      if (!receive(sock, r)) break;
      emit(stdout, to_json(r));
      std::lock_guard<std::mutex> g(mu);
      rx.push_back(r);
      used.push_back(false);
      cv.notify_all();
    }
    std::lock_guard<std::mutex> g(mu);
    closed = true;
    cv.notify_all();
  }

  void keepalive_loop() {
    while (!quit) {
      std::this_thread::sleep_for(std::chrono::milliseconds(40));
      if (keepalive && !quit) {
        igtl::GetStatusMessage::Pointer k = igtl::GetStatusMessage::New();
        k->SetDeviceName("KEEPALIVE");
        send(sock, k, version, next_keepalive_mid++);
      }
    }
  }

  void send_script(igtl::MessageBase* m) {
    {
      std::lock_guard<std::mutex> g(mu);
      mark = rx.size();
    }
    Meta meta;
    meta.swap(next_meta);
    if (!send(sock, m, version, next_mid++, meta)) {
      fprintf(stderr, "igtl_peer: send failed\n");
      finish(5);
    }
  }

  std::string qid() {
    char b[16];
    snprintf(b, sizeof b, "%04d", next_qid++);
    return b;
  }

  // Wait for a message; returns its index. Exits on timeout / close.
  size_t wait(const std::string& type, const std::string& device, double timeout) {
    std::unique_lock<std::mutex> l(mu);
    auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(timeout);
    while (true) {
      for (size_t i = mark; i < rx.size(); ++i) {
        if (!used[i] && (type == "*" || rx[i].type == type) && rx[i].device == device) {
          used[i] = true;
          return i;
        }
      }
      if (closed) {
        l.unlock();
        fprintf(stderr, "igtl_peer: connection closed while waiting for %s %s\n", type.c_str(), device.c_str());
        finish(5);
      }
      if (cv.wait_until(l, deadline) == std::cv_status::timeout) {
        l.unlock();
        fprintf(stderr, "igtl_peer: timed out waiting for %s %s\n", type.c_str(), device.c_str());
        finish(3);
      }
    }
  }

  [[noreturn]] void finish(int code) {
    fflush(stdout);
    fflush(stderr);
    std::_Exit(code);
  }
};

bool parse_matrix(std::istringstream& in, igtl::Matrix4x4& m) {
  identity(m);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 4; ++j)
      if (!(in >> m[i][j])) return false;
  return true;
}

int run_nav(const std::string& host, int port, int version, std::istream& script, double timeout_s, int linger_ms) {
  Nav nav;
  nav.version = version;
  nav.timeout_s = timeout_s;
  nav.sock = igtl::ClientSocket::New();
  if (nav.sock->ConnectToServer(host.c_str(), port) != 0) {
    fprintf(stderr, "igtl_peer: cannot connect to %s:%d\n", host.c_str(), port);
    return 2;
  }
  std::thread rd(&Nav::reader, &nav);
  std::thread ka(&Nav::keepalive_loop, &nav);
  std::string line;
  int lineno = 0;
  while (std::getline(script, line)) {
    ++lineno;
    auto hash = line.find('#');
    if (hash != std::string::npos) line.resize(hash);
    std::istringstream in(line);
    std::string op;
    if (!(in >> op)) continue;
    if (op == "CMD") {
      std::string text;
      in >> text;
      auto m = string_msg("CMD_" + nav.qid(), text);
      nav.send_script(m);
    } else if (op == "CLB" || op == "TGT") {
      igtl::Matrix4x4 mat;
      if (!parse_matrix(in, mat)) {
        fprintf(stderr, "igtl_peer: line %d: %s needs 12 numbers\n", lineno, op.c_str());
        nav.finish(2);
      }
      auto m = transform_msg(op + "_" + nav.qid(), mat);
      nav.send_script(m);
    } else if (op == "GET_TRANS") {
      std::string dev;
      in >> dev;
      igtl::GetTransformMessage::Pointer m = igtl::GetTransformMessage::New();
      m->SetDeviceName(dev.c_str());
      nav.send_script(m);
    } else if (op == "GET_STATUS") {
      std::string dev;
      in >> dev;
      igtl::GetStatusMessage::Pointer m = igtl::GetStatusMessage::New();
      m->SetDeviceName(dev.c_str());
      nav.send_script(m);
    } else if (op == "WAIT") {
      std::string type, dev;
      int code = -1;
      in >> type >> dev;
      if (!(in >> code)) code = -1;
      size_t i = nav.wait(type, dev, nav.timeout_s);
      std::lock_guard<std::mutex> g(nav.mu);
      const Rx& r = nav.rx[i];
      if (code >= 0 && r.is_status && r.code != code) {
        fprintf(stderr, "igtl_peer: line %d: STATUS %s code %d (%s), expected %d\n", lineno, dev.c_str(), r.code,
                r.status.c_str(), code);
        nav.finish(4);
      }
    } else if (op == "MOVE") {
      double t = 30.0;
      if (!(in >> t)) t = 30.0;
      nav.keepalive = true;
      auto m = string_msg("CMD_" + nav.qid(), "MOVE_TO_TARGET");
      nav.send_script(m);
      nav.wait("STATUS", "MOVE_TO_TARGET", t);
      nav.keepalive = false;
    } else if (op == "META") {
      std::string key, value;
      if (!(in >> key >> value) || version != 2) {
        fprintf(stderr, "igtl_peer: line %d: META KEY VALUE needs --v2\n", lineno);
        nav.finish(2);
      }
      nav.next_meta.emplace_back(key, value);
    } else if (op == "KEEPALIVE") {
      std::string v;
      in >> v;
      nav.keepalive = (v == "on" || v == "ON" || v == "1");
    } else if (op == "SLEEP") {
      int ms = 0;
      in >> ms;
      std::this_thread::sleep_for(std::chrono::milliseconds(ms));
    } else {
      fprintf(stderr, "igtl_peer: line %d: unknown command %s\n", lineno, op.c_str());
      nav.finish(2);
    }
  }
  nav.keepalive = false;
  std::this_thread::sleep_for(std::chrono::milliseconds(linger_ms));
  nav.quit = true;
  ka.join();
  nav.sock->CloseSocket();
  rd.join();
  fflush(stdout);
  return 0;
}

// ------------------------------------------------------------------ robot mode

void serve(igtl::ClientSocket::Pointer sock) {
  bool have_target = false;
  igtl::Matrix4x4 target;
  identity(target);
  std::vector<std::thread> later;
  while (true) {
    Rx r;
    if (!receive(sock, r)) break;
    emit(stdout, to_json(r));
    int v = r.header_version;
    uint32_t id = r.message_id;
    if (r.is_string && r.device.rfind("CMD_", 0) == 0) {
      auto ack = string_msg("ACK_" + r.device.substr(4), r.text);
      send(sock, ack, v, id);
      if (r.text == "MOVE_TO_TARGET") {
        later.emplace_back([sock, v, id]() {
          std::this_thread::sleep_for(std::chrono::milliseconds(100));
          auto st = status_msg("MOVE_TO_TARGET", igtl::StatusMessage::STATUS_OK, "target reached");
          send(sock, st, v, id);
        });
      } else {
        auto st = status_msg(r.text, igtl::StatusMessage::STATUS_OK, "done");
        send(sock, st, v, id);
      }
    } else if (r.has_matrix && (r.device.rfind("CLB_", 0) == 0 || r.device.rfind("TGT_", 0) == 0)) {
      bool tgt = r.device[0] == 'T';
      auto ack = transform_msg("ACK_" + r.device.substr(4), r.m);
      send(sock, ack, v, id);
      auto st = status_msg(tgt ? "TARGET" : "CALIBRATION", igtl::StatusMessage::STATUS_OK,
                           tgt ? "target reachable" : "registration received");
      send(sock, st, v, id);
      if (tgt) {
        memcpy(target, r.m, sizeof target);
        have_target = true;
        auto reach = transform_msg("REACHABLE_TARGET", r.m);
        send(sock, reach, v, id);
      }
    } else if (r.type == "GET_STATUS") {
      auto st = status_msg(r.device, igtl::StatusMessage::STATUS_OK, "idle");
      send(sock, st, v, id);
    } else if (r.type == "GET_TRANS" || r.type == "GET_TRANSFOR" || r.type == "GET_TRANSFORM") {
      std::string dev = r.device.empty() ? "CURRENT_POSITION" : r.device;
      if (dev == "CURRENT_POSITION" || (dev == "REACHABLE_TARGET" && have_target)) {
        auto t = transform_msg(dev, target);
        send(sock, t, v, id);
      } else {
        auto st = status_msg(dev, igtl::StatusMessage::STATUS_NOT_FOUND, "no data");
        send(sock, st, v, id);
      }
    }
  }
  for (auto& t : later) t.join();
  sock->CloseSocket();
}

int run_robot(int port) {
  igtl::ServerSocket::Pointer server = igtl::ServerSocket::New();
  if (server->CreateServer(port) != 0) {
    fprintf(stderr, "igtl_peer: cannot listen on port %d\n", port);
    return 2;
  }
  {
    std::lock_guard<std::mutex> g(out_mutex);
    printf("igtl_peer robot listening on 127.0.0.1:%d\n", server->GetServerPort());
    fflush(stdout);
  }
  while (true) {
    igtl::ClientSocket::Pointer sock = server->WaitForConnection(1000);
    if (sock.IsNotNull()) serve(sock);
  }
}

int usage() {
  fprintf(stderr,
          "usage: igtl_peer nav HOST PORT [--v2] [--script FILE] [--timeout S] [--linger-ms MS]\n"
          "       igtl_peer robot PORT\n");
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  signal(SIGPIPE, SIG_IGN);
  if (argc < 2) return usage();
  std::string mode = argv[1];
  if (mode == "robot" && argc == 3) return run_robot(atoi(argv[2]));
  if (mode != "nav" || argc < 4) return usage();
  std::string host = argv[2], script_path;
  int port = atoi(argv[3]), version = 1, linger_ms = 300;
  double timeout_s = 10.0;
  for (int i = 4; i < argc; ++i) {
    std::string a = argv[i];
    if (a == "--v2") version = 2;
    else if (a == "--script" && i + 1 < argc) script_path = argv[++i];
    else if (a == "--timeout" && i + 1 < argc) timeout_s = atof(argv[++i]);
    else if (a == "--linger-ms" && i + 1 < argc) linger_ms = atoi(argv[++i]);
    else return usage();
  }
  if (script_path.empty()) return run_nav(host, port, version, std::cin, timeout_s, linger_ms);
  std::ifstream f(script_path);
  if (!f) {
    fprintf(stderr, "igtl_peer: cannot read %s\n", script_path.c_str());
    return 2;
  }
  return run_nav(host, port, version, f, timeout_s, linger_ms);
}
