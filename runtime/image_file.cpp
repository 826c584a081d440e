#include "runtime/image_file.h"

#include <array>
#include <cstdint>
#include <cstring>
#include <fstream>
#include <iterator>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "base/atomic_file.h"
#include "base/error.h"

namespace wam {
namespace {

namespace fs = std::filesystem;

constexpr uintmax_t kMaxFileBytes = uintmax_t(1) << 30;
const unsigned char kPngSignature[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};

enum class Format { kPng, kJpeg, kOther };

Format sniff(const std::string& bytes) {
  const auto* b = reinterpret_cast<const unsigned char*>(bytes.data());
  if (bytes.size() >= 8 && std::memcmp(b, kPngSignature, 8) == 0) return Format::kPng;
  if (bytes.size() >= 3 && b[0] == 0xff && b[1] == 0xd8 && b[2] == 0xff) return Format::kJpeg;
  return Format::kOther;
}

uint32_t crc32(const unsigned char* data, size_t size) {  // PNG's CRC-32 (ISO 3309, reflected 0xEDB88320)
  static const auto table = [] {
    std::array<uint32_t, 256> t{};
    for (uint32_t n = 0; n < 256; ++n) {
      uint32_t c = n;
      for (int k = 0; k < 8; ++k) c = c & 1 ? 0xEDB88320u ^ (c >> 1) : c >> 1;
      t[n] = c;
    }
    return t;
  }();
  uint32_t c = 0xFFFFFFFFu;
  for (size_t i = 0; i < size; ++i) c = table[(c ^ data[i]) & 0xff] ^ (c >> 8);
  return c ^ 0xFFFFFFFFu;
}

// libpng reports a damaged file on stderr itself before OpenCV returns, which would put a second line beside
// the one error line, so the chunk structure is checked first: after the signature, chunks of length, type,
// data and CRC-32 inside the file, IHDR first, up to IEND. (Damage inside the compressed pixels under valid
// CRCs still reaches libpng.)
void check_png_chunks(const std::string& bytes, const std::string& where) {
  const auto* b = reinterpret_cast<const unsigned char*>(bytes.data());
  auto be32 = [&](size_t at) { return uint32_t(b[at]) << 24 | uint32_t(b[at + 1]) << 16 | uint32_t(b[at + 2]) << 8 | b[at + 3]; };
  size_t at = 8;
  for (int index = 0;; ++index) {
    if (bytes.size() - at < 12) fail(where, ": a damaged or truncated PNG (it ends inside chunk ", index, ", before IEND)");
    const uint32_t length = be32(at);
    if (length > bytes.size() - at - 12) fail(where, ": a damaged or truncated PNG (chunk ", index, " runs past the end of the file)");
    const std::string type = bytes.substr(at + 4, 4);
    if (crc32(b + at + 4, size_t(length) + 4) != be32(at + 8 + length))
      fail(where, ": a damaged PNG (chunk ", index, ", '", type, "', fails its CRC)");
    if (index == 0 && type != "IHDR") fail(where, ": a damaged PNG (its first chunk is not IHDR)");
    if (type == "IEND") return;
    at += size_t(length) + 12;
  }
}

// libjpeg decodes a truncated file without complaint, filling the rest with gray, where Pillow refuses it
// ("image file is truncated"): the last scan (SOS, FF DA) must be followed by the end-of-image marker (FF D9).
// Inside a scan's entropy-coded data every FF byte is stuffed (FF 00), so neither marker can occur there.
void check_jpeg_end(const std::string& bytes, const std::string& where) {
  const size_t scan = bytes.rfind("\xff\xda");
  if (scan == std::string::npos || bytes.find("\xff\xd9", scan + 2) == std::string::npos)
    fail(where, ": a truncated JPEG (no end-of-image marker after its last scan)");
}

}  // namespace

RgbImage read_rgb_image(const fs::path& path) {
  const std::string where = path.string();
  if (!fs::exists(path)) fail(where, ": no such file");
  if (!fs::is_regular_file(path)) fail(where, ": not a regular file");
  if (fs::file_size(path) > kMaxFileBytes) fail(where, ": larger than ", kMaxFileBytes, " bytes; not a camera image");
  std::string bytes;
  {
    std::ifstream file(path, std::ios::binary);
    if (!file) fail(where, ": cannot open");
    bytes.assign(std::istreambuf_iterator<char>(file), std::istreambuf_iterator<char>());
    if (file.bad()) fail(where, ": cannot read");
  }
  const Format format = sniff(bytes);
  if (format == Format::kOther) fail(where, ": not a PNG or JPEG file (the only camera image formats read)");
  if (format == Format::kPng) check_png_chunks(bytes, where);
  if (format == Format::kJpeg) check_jpeg_end(bytes, where);
  // IMREAD_UNCHANGED: the file's own depth and channels (so 16 bits and alpha can be told apart), and no EXIF
  // rotation, as Pillow's Image.open.
  cv::Mat m;
  try {
    m = cv::imdecode(cv::Mat(1, int(bytes.size()), CV_8UC1, bytes.data()), cv::IMREAD_UNCHANGED);
  } catch (const cv::Exception& e) {
    fail(where, ": cannot decode the ", format == Format::kPng ? "PNG" : "JPEG", " image (", e.err, ")");
  }
  if (m.empty()) fail(where, ": cannot decode the ", format == Format::kPng ? "PNG" : "JPEG", " image (damaged or truncated?)");
  if (m.depth() != CV_8U)
    fail(where, ": a ", m.depth() == CV_16U ? "16" : "non-8", "-bit image; camera images must be 8 bits per channel "
         "(convert it first, e.g. with the scaling its camera uses)");
  if (m.rows > kMaxImageSide || m.cols > kMaxImageSide)
    fail(where, ": ", m.rows, " x ", m.cols, " pixels (H x W); at most ", kMaxImageSide, " per side are read");
  cv::Mat rgb;
  switch (m.channels()) {
    case 1: cv::cvtColor(m, rgb, cv::COLOR_GRAY2RGB); break;
    case 2: {  // gray + alpha, should a decoder hand it over like this: keep the gray
      cv::Mat gray;
      cv::extractChannel(m, gray, 0);
      cv::cvtColor(gray, rgb, cv::COLOR_GRAY2RGB);
      break;
    }
    case 3: cv::cvtColor(m, rgb, cv::COLOR_BGR2RGB); break;
    case 4: cv::cvtColor(m, rgb, cv::COLOR_BGRA2RGB); break;  // alpha dropped, as convert("RGB")
    default: fail(where, ": ", m.channels(), " channels; expected gray, RGB or RGBA");
  }
  RgbImage out(rgb.rows, rgb.cols);
  for (int64_t y = 0; y < out.height; ++y) std::memcpy(out.row(y), rgb.ptr(int(y)), size_t(3 * out.width));
  return out;
}

void write_rgb_png(const fs::path& path, const RgbView& image) {
  cv::Mat bgr(int(image.height), int(image.width), CV_8UC3);
  for (int64_t y = 0; y < image.height; ++y) std::memcpy(bgr.ptr(int(y)), image.row(y), size_t(3 * image.width));
  cv::cvtColor(bgr, bgr, cv::COLOR_RGB2BGR);
  std::vector<uchar> png;
  bool encoded = false;
  try {
    encoded = cv::imencode(".png", bgr, png);
  } catch (const cv::Exception& e) {
    fail(path.string(), ": cannot encode a PNG (", e.err, ")");
  }
  if (!encoded) fail(path.string(), ": cannot encode a PNG");
  write_file_atomically(path, std::string_view(reinterpret_cast<const char*>(png.data()), png.size()));
}

}  // namespace wam
