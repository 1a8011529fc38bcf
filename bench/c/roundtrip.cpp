// roundtrip.cpp: the C++ client of bench/c_side_by_side.rs, doing what bench/roundtrip.rs's Rust
// client does (`over_iceoryx`) through gmmdet.hpp: publish a 100-detection frame by copy, wait
// for its verdicts (busy-polling with a pause, or sleeping on the event), release them, and
// record the time from just before the publish to the verdicts released. The first WARMUP
// frames are not recorded.
//
//   roundtrip SERVICE POOL DIM DETECTOR_ID FRAMES WARMUP spin|event OUT
//
// POOL: little-endian f32 frames of 100 x DIM logits, back to back (the harness writes the
// Rust bench's frames there); frame i publishes pool frame i % (number of frames). OUT gets the
// FRAMES round trips as little-endian u64 nanoseconds, for the harness to summarise alike for
// every client. Exits 1 if a verdict arrives out of order or the subscriber counted a loss.
#include <gmmdet/gmmdet.hpp>

#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iostream>
#include <iterator>
#include <string>
#include <thread>
#include <vector>

namespace {

constexpr std::size_t batch = 100;

// std::hint::spin_loop's instruction: what the Rust client runs between polls.
inline void spin_pause() {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#elif defined(__aarch64__)
    asm volatile("yield");
#endif
}

struct Args {
    std::string service, pool, out;
    std::uint32_t dim = 0;
    std::uint64_t detector_id = 0, frames = 0, warmup = 0;
    bool spin = false;
};

Args parse(int argc, char **argv) {
    if (argc != 9 || (std::strcmp(argv[7], "spin") != 0 && std::strcmp(argv[7], "event") != 0)) {
        std::cerr << "usage: roundtrip SERVICE POOL DIM DETECTOR_ID FRAMES WARMUP spin|event OUT\n";
        std::exit(2);
    }
    Args a;
    a.service = argv[1];
    a.pool = argv[2];
    a.dim = static_cast<std::uint32_t>(std::strtoul(argv[3], nullptr, 10));
    a.detector_id = std::strtoull(argv[4], nullptr, 10);
    a.frames = std::strtoull(argv[5], nullptr, 10);
    a.warmup = std::strtoull(argv[6], nullptr, 10);
    a.spin = std::strcmp(argv[7], "spin") == 0;
    a.out = argv[8];
    return a;
}

// The pool's frames, each batch x dim floats.
std::vector<std::vector<float>> read_pool(const std::string &path, std::uint32_t dim) {
    std::ifstream f(path, std::ios::binary);
    std::vector<char> bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    const std::size_t frame_bytes = batch * dim * sizeof(float);
    if (!f.good() && !f.eof()) {
        throw std::runtime_error("cannot read " + path);
    }
    if (dim == 0 || bytes.empty() || bytes.size() % frame_bytes != 0) {
        throw std::runtime_error(path + ": not whole frames of 100 x " + std::to_string(dim) +
                                 " f32");
    }
    std::vector<std::vector<float>> pool(bytes.size() / frame_bytes,
                                         std::vector<float>(batch * dim));
    for (std::size_t i = 0; i < pool.size(); i++) {
        std::memcpy(pool[i].data(), bytes.data() + i * frame_bytes, frame_bytes);
    }
    return pool;
}

// Waits up to 10 s for the scorer on both legs, as the Rust client does.
void wait_for_scorer(const gmmdet::Publisher &det, const gmmdet::Subscriber &sub) {
    const auto end = std::chrono::steady_clock::now() + std::chrono::seconds(10);
    while ((det.scorers() == 0 || sub.scorers() == 0) && std::chrono::steady_clock::now() < end) {
        std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
}

// One round trip of frame `i`: publish, wait, check, release. Returns the nanoseconds taken.
std::uint64_t round_trip(gmmdet::Publisher &det, gmmdet::Subscriber &sub,
                         const std::vector<gmmdet::DetectionMeta> &metas,
                         const std::vector<float> &logits, std::uint64_t i, bool spin) {
    const std::uint64_t capture = gmmdet::monotonic_ns();
    det.publish(i, capture, metas, logits);
    const auto timeout = spin ? std::chrono::nanoseconds(0) : std::chrono::nanoseconds(1000000000);
    for (;;) {
        if (auto b = sub.wait(timeout)) {
            if (b->header().frame_id != i) {
                throw std::runtime_error("verdicts out of order: frame " +
                                         std::to_string(b->header().frame_id) + ", expected " +
                                         std::to_string(i));
            }
            break; // the batch is released here, before the clock is read
        }
        spin_pause();
    }
    return gmmdet::monotonic_ns() - capture;
}

void write_ns(const std::string &path, const std::vector<std::uint64_t> &ns) {
    std::ofstream f(path, std::ios::binary | std::ios::trunc);
    for (std::uint64_t v : ns) {
        unsigned char le[8];
        for (int k = 0; k < 8; k++) {
            le[k] = static_cast<unsigned char>(v >> (8 * k));
        }
        f.write(reinterpret_cast<const char *>(le), sizeof le);
    }
    if (!f) {
        throw std::runtime_error("cannot write " + path);
    }
}

int run(const Args &a) {
    const auto pool = read_pool(a.pool, a.dim);
    gmmdet::Publisher det(a.service, a.detector_id, a.dim, gmmdet::Head::softmax);
    gmmdet::Subscriber sub(a.service);
    wait_for_scorer(det, sub);
    gmmdet::DetectionMeta meta{};
    meta.x2 = meta.y2 = 10.0f;
    meta.score = 0.9f;
    meta.label = 0;
    const std::vector<gmmdet::DetectionMeta> metas(batch, meta);
    std::vector<std::uint64_t> rtt;
    rtt.reserve(a.frames);
    for (std::uint64_t i = 0; i < a.frames + a.warmup; i++) {
        const std::uint64_t t = round_trip(det, sub, metas, pool[i % pool.size()], i, a.spin);
        if (i >= a.warmup) {
            rtt.push_back(t);
        }
    }
    const gmmdet::LossCounters lost = sub.counters();
    if (lost.lost_frames != 0) {
        std::cerr << "roundtrip: " << lost.lost_frames << " frames lost\n";
        return 1;
    }
    write_ns(a.out, rtt);
    return 0;
}

} // namespace

int main(int argc, char **argv) {
    try {
        return run(parse(argc, argv));
    } catch (const std::exception &e) {
        std::cerr << "roundtrip: " << e.what() << "\n";
        return 1;
    }
}
