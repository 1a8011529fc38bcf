// detector: publishes frames of logits the way a TensorRT (or ONNX Runtime, OpenVINO) engine
// hands them over: one contiguous float buffer of [rows, D] logits beside boxes, scores and
// labels arrays. Each frame is published zero-copy: loan a sample for its n rows, write the
// rows straight into the loan (where a cudaMemcpy from the device buffer would land), send.
//
// Here the "engine output" is read from files, so a test can replay known logits:
//   --logits FILE   raw little-endian float32, rows x D, row-major (numpy: a.astype('<f4').tofile)
//   --meta FILE     optional text, one line per row: "x1 y1 x2 y2 score label" (floats, then an
//                   unsigned class); without it every box is 0 0 0 0, every score 1 and the
//                   label the argmax of the row's class logits (softmax: all but the last,
//                   the background)
//   --frame-size N  frames of N rows each (the file holds a multiple of N rows), or
//   --frame-size N1,N2,...  one frame per entry, in order (the file holds exactly their sum;
//                   0 is a frame without detections)
// Frames are numbered from --first-frame (default 0) without gaps. The detector waits for a
// scorer (gmmdet serve) to subscribe before the first frame, up to --scorer-timeout seconds.
//
// usage: detector --dim D --logits FILE --frame-size N[,N...] [--meta FILE] [--service NAME]
//                 [--detector-id ID] [--head softmax|sigmoid] [--first-frame ID] [--rate HZ]
//                 [--scorer-timeout SECS]
#include <gmmdet/gmmdet.hpp>

#include <cerrno>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#if !defined(__BYTE_ORDER__) || __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the --logits file is little-endian float32 and read as it lies: a little-endian host only"
#endif

namespace {

/// A bad command line: printed with the usage, exit status 2.
struct UsageError : std::runtime_error {
    using std::runtime_error::runtime_error;
};

struct Options {
    std::string service = "gmmdet";
    std::uint64_t detector_id = 1;
    std::uint32_t dim = 0;
    gmmdet::Head head = gmmdet::Head::softmax;
    std::string logits_path;
    std::string meta_path;
    std::vector<std::size_t> frame_sizes;
    std::uint64_t first_frame = 0;
    double rate = 100.0;
    double scorer_timeout = 10.0;
};

/// What an inference engine leaves in its output bindings for all frames, row after row.
struct EngineOutput {
    std::size_t rows = 0;
    std::vector<float> logits; // rows x D
    std::vector<float> boxes;  // rows x 4: x1 y1 x2 y2
    std::vector<float> scores; // rows
    std::vector<std::uint32_t> labels; // rows
};

std::uint64_t parse_u64(const std::string &flag, const std::string &text) {
    char *end = nullptr;
    errno = 0;
    const unsigned long long v = std::strtoull(text.c_str(), &end, 10);
    if (text.empty() || text[0] == '-' || *end != '\0' || errno == ERANGE) {
        throw UsageError(flag + ": '" + text + "' is not an unsigned integer");
    }
    return v;
}

double parse_positive(const std::string &flag, const std::string &text, bool zero_ok) {
    char *end = nullptr;
    const double v = std::strtod(text.c_str(), &end);
    if (text.empty() || *end != '\0' || !(v >= 0.0) || v > 1e9 || (!zero_ok && v == 0.0)) {
        throw UsageError(flag + ": '" + text + "' is not a number in " +
                         (zero_ok ? "[0, 1e9]" : "(0, 1e9]"));
    }
    return v;
}

std::vector<std::size_t> parse_sizes(const std::string &text) {
    std::vector<std::size_t> sizes;
    std::stringstream in(text);
    std::string item;
    while (std::getline(in, item, ',')) {
        const std::uint64_t n = parse_u64("--frame-size", item);
        if (n > GMMDET_MAX_DETECTIONS) {
            throw UsageError("--frame-size: " + item + " is more than " +
                             std::to_string(GMMDET_MAX_DETECTIONS) + " detections");
        }
        sizes.push_back(static_cast<std::size_t>(n));
    }
    if (sizes.empty() || text.back() == ',') {
        throw UsageError("--frame-size: '" + text + "' is not N or N1,N2,...");
    }
    return sizes;
}

/// One flag and its value into `o`.
void set_option(Options &o, const std::string &flag, const std::string &value) {
    if (flag == "--service") {
        o.service = value;
    } else if (flag == "--detector-id") {
        o.detector_id = parse_u64(flag, value);
    } else if (flag == "--dim") {
        const std::uint64_t d = parse_u64(flag, value);
        if (d == 0 || d > 4096) {
            throw UsageError("--dim: " + value + " is not in 1..4096");
        }
        o.dim = static_cast<std::uint32_t>(d);
    } else if (flag == "--head") {
        if (value != "softmax" && value != "sigmoid") {
            throw UsageError("--head: '" + value + "' is neither softmax nor sigmoid");
        }
        o.head = value == "softmax" ? gmmdet::Head::softmax : gmmdet::Head::sigmoid;
    } else if (flag == "--logits") {
        o.logits_path = value;
    } else if (flag == "--meta") {
        o.meta_path = value;
    } else if (flag == "--frame-size") {
        o.frame_sizes = parse_sizes(value);
    } else if (flag == "--first-frame") {
        o.first_frame = parse_u64(flag, value);
    } else if (flag == "--rate") {
        o.rate = parse_positive(flag, value, true);
    } else if (flag == "--scorer-timeout") {
        o.scorer_timeout = parse_positive(flag, value, false);
    } else {
        throw UsageError("unknown flag '" + flag + "'");
    }
}

Options parse_options(int argc, char **argv) {
    Options o;
    for (int i = 1; i < argc; i += 2) {
        const std::string flag = argv[i];
        if (i + 1 >= argc) {
            throw UsageError(flag + " needs a value");
        }
        set_option(o, flag, argv[i + 1]);
    }
    if (o.dim == 0 || o.logits_path.empty() || o.frame_sizes.empty()) {
        throw UsageError("--dim, --logits and --frame-size are required");
    }
    return o;
}

std::vector<float> read_logits(const std::string &path, std::uint32_t dim) {
    std::ifstream in(path, std::ios::binary | std::ios::ate);
    if (!in) {
        throw std::runtime_error("--logits: cannot open " + path);
    }
    const auto bytes = static_cast<std::size_t>(in.tellg());
    const std::size_t row_bytes = sizeof(float) * dim;
    if (bytes % row_bytes != 0) {
        throw std::runtime_error("--logits: " + path + " holds " + std::to_string(bytes) +
                                 " bytes, not a whole number of rows of D = " +
                                 std::to_string(dim) + " float32");
    }
    std::vector<float> logits(bytes / sizeof(float));
    in.seekg(0);
    in.read(reinterpret_cast<char *>(logits.data()), static_cast<std::streamsize>(bytes));
    if (!in) {
        throw std::runtime_error("--logits: reading " + path + " failed");
    }
    return logits;
}

void read_meta(const std::string &path, EngineOutput &out) {
    std::ifstream in(path);
    if (!in) {
        throw std::runtime_error("--meta: cannot open " + path);
    }
    for (std::size_t i = 0; i < out.rows; ++i) {
        std::string line;
        std::uint64_t label = 0;
        if (!std::getline(in, line)) {
            throw std::runtime_error("--meta: " + path + " has " + std::to_string(i) +
                                     " lines, the logits " + std::to_string(out.rows) + " rows");
        }
        std::istringstream fields(line);
        float *box = &out.boxes[4 * i];
        if (!(fields >> box[0] >> box[1] >> box[2] >> box[3] >> out.scores[i] >> label) ||
            label > UINT32_MAX || !(fields >> std::ws).eof()) {
            throw std::runtime_error("--meta: " + path + " line " + std::to_string(i + 1) +
                                     " is not 'x1 y1 x2 y2 score label': " + line);
        }
        out.labels[i] = static_cast<std::uint32_t>(label);
    }
    std::string extra;
    if (in >> extra) {
        throw std::runtime_error("--meta: " + path + " has more lines than the logits' " +
                                 std::to_string(out.rows) + " rows");
    }
}

/// No side file: a unit score, an empty box and the argmax class.
void synthesize_meta(const Options &o, EngineOutput &out) {
    const std::size_t classes =
        o.head == gmmdet::Head::softmax && o.dim > 1 ? o.dim - 1 : o.dim;
    for (std::size_t i = 0; i < out.rows; ++i) {
        const float *row = &out.logits[i * o.dim];
        std::size_t best = 0;
        for (std::size_t j = 1; j < classes; ++j) {
            best = row[j] > row[best] ? j : best;
        }
        out.scores[i] = 1.0f;
        out.labels[i] = static_cast<std::uint32_t>(best);
    }
}

EngineOutput load_engine_output(const Options &o) {
    EngineOutput out;
    out.logits = read_logits(o.logits_path, o.dim);
    out.rows = out.logits.size() / o.dim;
    out.boxes.assign(4 * out.rows, 0.0f);
    out.scores.assign(out.rows, 0.0f);
    out.labels.assign(out.rows, 0);
    if (o.meta_path.empty()) {
        synthesize_meta(o, out);
    } else {
        read_meta(o.meta_path, out);
    }
    return out;
}

/// Every frame's row count: N repeated over the file, or the list as given.
std::vector<std::size_t> frame_plan(const Options &o, std::size_t rows) {
    if (o.frame_sizes.size() == 1) {
        const std::size_t n = o.frame_sizes[0];
        if (n == 0 || rows % n != 0) {
            throw std::runtime_error("--frame-size " + std::to_string(n) + ": the logits hold " +
                                     std::to_string(rows) + " rows, not a multiple of it");
        }
        return std::vector<std::size_t>(rows / n, n);
    }
    std::size_t total = 0;
    for (std::size_t n : o.frame_sizes) {
        total += n;
    }
    if (total != rows) {
        throw std::runtime_error("--frame-size: the frames add up to " + std::to_string(total) +
                                 " rows, the logits hold " + std::to_string(rows));
    }
    return o.frame_sizes;
}

/// Rows [first, first + loan.size()) of the engine output into the loaned sample.
void write_frame(const gmmdet::Loan &loan, const EngineOutput &out, std::size_t first) {
    const gmmdet::Span<gmmdet::DetectionMeta> metas = loan.metas();
    for (std::size_t i = 0; i < metas.size(); ++i) {
        const float *box = &out.boxes[4 * (first + i)];
        metas[i] = gmmdet::DetectionMeta{box[0], box[1], box[2], box[3], out.scores[first + i],
                                         out.labels[first + i]};
    }
    // One contiguous block: the logits of consecutive rows are consecutive in both buffers.
    const gmmdet::Rows<float> logits = loan.logits();
    if (!logits.empty()) {
        std::memcpy(logits.data(), &out.logits[first * loan.logit_dim()],
                    logits.flat().size() * sizeof(float));
    }
}

int run(const Options &o) {
    const EngineOutput out = load_engine_output(o);
    const std::vector<std::size_t> plan = frame_plan(o, out.rows);
    gmmdet::Publisher publisher(o.service, o.detector_id, o.dim, o.head);
    if (!publisher.wait_for_scorer(std::chrono::duration<double>(o.scorer_timeout))) {
        std::fprintf(stderr, "detector: no scorer on %s/logits within %g s\n", o.service.c_str(),
                     o.scorer_timeout);
        return 1;
    }
    std::printf("detector: scorer ready, publishing %zu frames on %s/logits (D = %u)\n",
                plan.size(), o.service.c_str(), o.dim);
    std::fflush(stdout);
    const auto period = std::chrono::duration_cast<std::chrono::steady_clock::duration>(
        std::chrono::duration<double>(o.rate > 0.0 ? 1.0 / o.rate : 0.0));
    auto next = std::chrono::steady_clock::now();
    std::size_t row = 0;
    for (std::size_t f = 0; f < plan.size(); ++f) {
        gmmdet::Loan loan = publisher.loan(plan[f]);
        write_frame(loan, out, row);
        publisher.send(std::move(loan), o.first_frame + f, gmmdet::monotonic_ns());
        row += plan[f];
        next += period;
        std::this_thread::sleep_until(next);
    }
    // Keep the publisher a moment so the scorer takes the last sample before it goes away.
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
    std::printf("detector: published %zu frames\n", plan.size());
    return 0;
}

} // namespace

int main(int argc, char **argv) {
    try {
        return run(parse_options(argc, argv));
    } catch (const UsageError &e) {
        std::fprintf(stderr,
                     "detector: %s\nusage: detector --dim D --logits FILE --frame-size N[,N...] "
                     "[--meta FILE] [--service NAME] [--detector-id ID] "
                     "[--head softmax|sigmoid] [--first-frame ID] [--rate HZ] "
                     "[--scorer-timeout SECS]\n",
                     e.what());
        return 2;
    } catch (const std::exception &e) {
        std::fprintf(stderr, "detector: %s\n", e.what());
        return 1;
    }
}
