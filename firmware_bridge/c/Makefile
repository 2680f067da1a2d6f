# firmware_bridge/c: the C99 side of the serial pose link.
#   make            pose_decoder (the controller simulator), quat_check (the |q| rule on raw floats)
#   make check      unit tests against the shared vectors, then the fuzz target replayed on
#                   the vectors and REPLAY_MUTATIONS mutations of each (any compiler), ASan + UBSan
#   make fuzz       libFuzzer run of the parser (needs clang); FUZZ_SECONDS=60
CC ?= cc
CFLAGS ?= -O2
WARN := -std=c99 -pedantic -Wall -Wextra -Werror -Wshadow -Wcast-align -Wstrict-prototypes
# one float rounding per operation, as PROTOCOL.md section 4 specifies (no FMA contraction)
FP := -ffp-contract=off
SAN := -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g
PYTHON ?= python3
BUILD ?= build
FUZZ_SECONDS ?= 60
REPLAY_MUTATIONS ?= 300

.PHONY: all check fuzz clean

all: pose_decoder quat_check

pose_decoder: pose_decoder.c rcvlink.h
	$(CC) $(CFLAGS) $(WARN) $(FP) -o $@ pose_decoder.c

quat_check: quat_check.c rcvlink.h
	$(CC) $(CFLAGS) $(WARN) $(FP) -o $@ quat_check.c

VECTORS := ../vectors/messages.json ../vectors/rejected.json ../vectors/streams.json ../vectors/quat_edge.json \
	../vectors/v1_messages.json ../vectors/v2_messages.json

$(BUILD)/rcvlink_vectors.h: gen_vectors.py $(VECTORS)
	@mkdir -p $(BUILD)
	$(PYTHON) gen_vectors.py ../vectors > $@

$(BUILD)/test_rcvlink: test_rcvlink.c rcvlink.h $(BUILD)/rcvlink_vectors.h
	$(CC) -O1 $(WARN) $(FP) $(SAN) -I. -I$(BUILD) -o $@ test_rcvlink.c -lm

# the libFuzzer target without libFuzzer: gcc is enough
$(BUILD)/fuzz_replay: fuzz_parser.c fuzz_replay.c rcvlink.h
	@mkdir -p $(BUILD)
	$(CC) -O1 $(WARN) $(FP) $(SAN) -o $@ fuzz_parser.c fuzz_replay.c

check: $(BUILD)/test_rcvlink $(BUILD)/fuzz_replay
	$(BUILD)/test_rcvlink
	$(PYTHON) gen_vectors.py ../vectors --corpus $(BUILD)/corpus
	$(BUILD)/fuzz_replay -m $(REPLAY_MUTATIONS) $(BUILD)/corpus/*

$(BUILD)/fuzz_parser: fuzz_parser.c rcvlink.h
	@mkdir -p $(BUILD)
	clang -O1 -g $(WARN) $(FP) -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -o $@ fuzz_parser.c

fuzz: $(BUILD)/fuzz_parser
	$(PYTHON) gen_vectors.py ../vectors --corpus $(BUILD)/corpus
	$(BUILD)/fuzz_parser -max_total_time=$(FUZZ_SECONDS) -print_final_stats=1 $(BUILD)/corpus

clean:
	rm -rf $(BUILD) pose_decoder quat_check
