// Interop peer built on the official OpenIGTLink C++ library (Debian libopenigtlink-dev).
//
//   peer client HOST PORT N   connect to tiptrack serve, receive N TRANSFORMs (CRC checked by
//                             the library), print each, then send 3 TRANSFORMs back and exit.
//   peer server PORT N        act as PlusServer: accept one client (tiptrack serve), send N
//                             TRANSFORMs "StylusToTracker" at 100 Hz, then wait for the client
//                             to hang up (at most 5 s).
//   peer ranges PORT N        the same with N SENSOR messages "AcousticRanges" at 20 Hz: the
//                             ranges from (10, 20, 30) mm to the 4 beacons below, in the
//                             library's packed milli·metre unit (igtl::Unit).
//   peer ndranges PORT N      the same ranges as N NDARRAY messages (float32, SIZE {4}).
//
// Printed lines, one per message:  RECV <device> <sec> <frac> <12 numbers R11 R21 R31 .. TZ>
// Exit code 0 on success; every failure names what failed on stderr and exits non-zero.

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <unistd.h>

#include "igtlClientSocket.h"
#include "igtlMessageHeader.h"
#include "igtlNDArrayMessage.h"
#include "igtlOSUtil.h"
#include "igtlSensorMessage.h"
#include "igtlServerSocket.h"
#include "igtlUnit.h"
#include "igtl_unit.h"
#include "igtlTransformMessage.h"

#include <cmath>

static const double BEACONS[4][3] = {{-150, -150, -100}, {150, -150, -120}, {0, 170, -90}, {20, 10, 150}};

static int fail(const char* what) {
  std::fprintf(stderr, "peer: %s\n", what);
  return 1;
}

static int run_client(const char* host, int port, int n) {
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(host, port) != 0) return fail("cannot connect");
  socket->SetReceiveTimeout(5000);
  int got = 0;
  while (got < n) {
    igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
    header->InitPack();
    int r = socket->Receive(header->GetPackPointer(), header->GetPackSize());
    if (r != header->GetPackSize()) return fail("connection closed or timed out before N transforms");
    header->Unpack();
    if (std::strcmp(header->GetDeviceType(), "TRANSFORM") != 0) {
      socket->Skip(header->GetBodySizeToRead(), 1);
      continue;
    }
    igtl::TransformMessage::Pointer msg = igtl::TransformMessage::New();
    msg->SetMessageHeader(header);
    msg->AllocatePack();
    r = socket->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize());
    if (r != msg->GetPackBodySize()) return fail("short TRANSFORM body");
    if (!(msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) return fail("TRANSFORM failed the library's CRC check");
    igtl::Matrix4x4 m;
    msg->GetMatrix(m);
    unsigned int sec = 0, frac = 0;
    msg->GetTimeStamp(&sec, &frac);
    std::printf("RECV %s %u %u", msg->GetDeviceName(), sec, frac);
    for (int c = 0; c < 4; ++c)
      for (int row = 0; row < 3; ++row) std::printf(" %.9g", m[row][c]);
    std::printf("\n");
    ++got;
  }
  // Talk back: a server must take (and may ignore) what its clients send.
  for (int k = 0; k < 3; ++k) {
    igtl::TransformMessage::Pointer out = igtl::TransformMessage::New();
    out->SetDeviceName("PeerToServer");
    igtl::Matrix4x4 m;
    igtl::IdentityMatrix(m);
    m[0][3] = static_cast<float>(k);
    out->SetMatrix(m);
    out->Pack();
    if (socket->Send(out->GetPackPointer(), out->GetPackSize()) == 0) return fail("send failed");
  }
  std::fflush(stdout);
  socket->CloseSocket();
  return 0;
}

static igtl::ClientSocket::Pointer accept_one(int port, igtl::ServerSocket::Pointer server) {
  igtl::ClientSocket::Pointer socket;
  if (server->CreateServer(port) < 0) return socket;
  std::printf("LISTENING %d\n", port);
  std::fflush(stdout);
  for (int tries = 0; tries < 100 && !socket.IsNotNull(); ++tries) socket = server->WaitForConnection(100);
  return socket;
}

static int drain(igtl::ClientSocket::Pointer socket, int n) {
  std::printf("SENT %d\n", n);
  std::fflush(stdout);
  socket->SetReceiveTimeout(5000);
  char buf[4096];
  while (socket->Receive(buf, sizeof buf, 0) > 0) {
  }
  socket->CloseSocket();
  return 0;
}

// The range from the peer's tip (10, 20, 30) mm to beacon b.
static double range_to(int b) {
  const double tip[3] = {10.0, 20.0, 30.0};
  double d = 0;
  for (int i = 0; i < 3; ++i) d += (tip[i] - BEACONS[b][i]) * (tip[i] - BEACONS[b][i]);
  return std::sqrt(d);
}

// N range messages at 20 Hz: SENSOR in packed mm, or NDARRAY float32 of SIZE {4}.
static int run_ranges(int port, int n, bool ndarray) {
  igtl::ServerSocket::Pointer server = igtl::ServerSocket::New();
  igtl::ClientSocket::Pointer socket = accept_one(port, server);
  if (!socket.IsNotNull()) return fail("no client within 10 s");
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  igtl::Unit::Pointer unit = igtl::Unit::New();
  unit->Init();
  unit->SetPrefix(IGTL_UNIT_PREFIX_MILLI);
  unit->Append(IGTL_UNIT_SI_BASE_METER, 1);
  for (int k = 0; k < n; ++k) {
    igtl::MessageBase::Pointer msg;
    igtl::Array<igtlFloat32> array;
    if (ndarray) {
      array.SetSize(igtl::ArrayBase::IndexType(1, 4));
      // The raw array, not Array::SetValue (which scales its index by the element size).
      igtlFloat32* values = static_cast<igtlFloat32*>(array.GetRawArray());
      for (int b = 0; b < 4; ++b) values[b] = static_cast<igtlFloat32>(range_to(b));
      igtl::NDArrayMessage::Pointer nd = igtl::NDArrayMessage::New();
      nd->SetArray(igtl::NDArrayMessage::TYPE_FLOAT32, &array);
      msg = nd;
    } else {
      igtl::SensorMessage::Pointer sn = igtl::SensorMessage::New();
      sn->SetLength(4);
      sn->SetUnit(unit);
      for (int b = 0; b < 4; ++b) sn->SetValue(b, range_to(b));
      msg = sn;
    }
    msg->SetDeviceName("AcousticRanges");
    ts->GetTime();
    msg->SetTimeStamp(ts);
    msg->Pack();
    if (socket->Send(msg->GetPackPointer(), msg->GetPackSize()) == 0) return fail("send failed");
    igtl::Sleep(50);
  }
  return drain(socket, n);
}

static int run_server(int port, int n) {
  igtl::ServerSocket::Pointer server = igtl::ServerSocket::New();
  igtl::ClientSocket::Pointer socket = accept_one(port, server);
  if (!socket.IsNotNull()) return fail("no client within 10 s");
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  for (int k = 0; k < n; ++k) {
    igtl::TransformMessage::Pointer msg = igtl::TransformMessage::New();
    msg->SetDeviceName("StylusToTracker");
    igtl::Matrix4x4 m;
    igtl::IdentityMatrix(m);
    m[0][3] = 10.0f + 0.1f * k;  // moves along x at 10 mm/s
    m[1][3] = 20.0f;
    m[2][3] = 30.0f;
    msg->SetMatrix(m);
    ts->GetTime();
    msg->SetTimeStamp(ts);
    msg->Pack();
    if (socket->Send(msg->GetPackPointer(), msg->GetPackSize()) == 0) return fail("send failed");
    igtl::Sleep(10);
  }
  // Drain until the client hangs up (or 5 s), so the last messages are not cut off by a reset.
  return drain(socket, n);
}

int main(int argc, char** argv) {
  if (argc == 5 && std::strcmp(argv[1], "client") == 0) return run_client(argv[2], std::atoi(argv[3]), std::atoi(argv[4]));
  if (argc == 4 && std::strcmp(argv[1], "server") == 0) return run_server(std::atoi(argv[2]), std::atoi(argv[3]));
  if (argc == 4 && std::strcmp(argv[1], "ranges") == 0) return run_ranges(std::atoi(argv[2]), std::atoi(argv[3]), false);
  if (argc == 4 && std::strcmp(argv[1], "ndranges") == 0) return run_ranges(std::atoi(argv[2]), std::atoi(argv[3]), true);
  std::fprintf(stderr, "usage: peer client HOST PORT N | peer server PORT N | peer ranges PORT N | peer ndranges PORT N\n");
  return 2;
}
