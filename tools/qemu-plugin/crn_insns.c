/*
 * crn_insns: a QEMU TCG plugin counting executed guest instructions per crn stage.
 *
 * QEMU models no cycle counter (DWT) for Cortex-M, so the firmware marks its stage boundaries
 * instead: it calls the function `crn_stage_mark(code)` (symbol name configurable), which
 * stores `code = 0xCA7E0000 | stage << 1 | end` to memory. This plugin
 *   - adds the instruction count of every translation block to a per-vCPU counter when the
 *     block starts executing (an inline add, no call into the plugin),
 *   - instruments the stores of the instructions that belong to the marker symbol and reads the
 *     stored value, so it knows which stage begins or ends,
 *   - sums the count between each begin and end per stage (over all calls, e.g. all cameras),
 *   - prints at exit, one line each:
 *       STAGE <camera|radar|rvt|pool|lut> insns=<n> calls=<k>
 *       INSNS total=<n>
 * Spans: a code `0xCA7D0000 | id << 1 | end` (id < 2^15) opens or closes span `id`, for
 * measurements finer than a stage (the kernel benchmark of targets/cortex-m7). Each closed span
 * is reported, in the order it closed, as `SPAN <id> insns=<n>` (at most MAX_SPANS lines).
 * Counting is per translation block, so a block that the marker store splits is counted whole
 * on both sides: each stage total is exact up to the handful of instructions of the marker call.
 *
 * Arguments (`-plugin libcrn_insns.so,ARG=VALUE,...`):
 *   sym=NAME   marker function symbol (default crn_stage_mark)
 *   out=FILE   write the report to FILE instead of stderr
 *
 * Build: cc -shared -fPIC -O2 -o libcrn_insns.so crn_insns.c
 * Needs QEMU >= 9.2 (plugin API 4: memory values). The guest ELF must keep its symbol table
 * (QEMU resolves `sym` through the symbols it loaded with -kernel).
 */
#include <inttypes.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

/*
 * The part of QEMU's plugin API (include/qemu/qemu-plugin.h, API version 4) this plugin uses,
 * declared here from the API documentation because Debian does not ship the header. Types
 * and enumerations must match QEMU's ABI exactly.
 */
typedef uint64_t qemu_plugin_id_t;
typedef uint32_t qemu_plugin_meminfo_t;
struct qemu_info_t;
struct qemu_plugin_tb;
struct qemu_plugin_insn;
struct qemu_plugin_scoreboard;
typedef struct {
    struct qemu_plugin_scoreboard *score;
    size_t offset;
} qemu_plugin_u64;
enum qemu_plugin_cb_flags { QEMU_PLUGIN_CB_NO_REGS, QEMU_PLUGIN_CB_R_REGS, QEMU_PLUGIN_CB_RW_REGS };
enum qemu_plugin_mem_rw { QEMU_PLUGIN_MEM_R = 1, QEMU_PLUGIN_MEM_W, QEMU_PLUGIN_MEM_RW };
enum qemu_plugin_op { QEMU_PLUGIN_INLINE_ADD_U64, QEMU_PLUGIN_INLINE_STORE_U64 };
enum qemu_plugin_mem_value_type {
    QEMU_PLUGIN_MEM_VALUE_U8,
    QEMU_PLUGIN_MEM_VALUE_U16,
    QEMU_PLUGIN_MEM_VALUE_U32,
    QEMU_PLUGIN_MEM_VALUE_U64,
    QEMU_PLUGIN_MEM_VALUE_U128,
};
typedef struct {
    enum qemu_plugin_mem_value_type type;
    union {
        uint8_t u8;
        uint16_t u16;
        uint32_t u32;
        uint64_t u64;
        struct {
            uint64_t low;
            uint64_t high;
        } u128;
    } data;
} qemu_plugin_mem_value;

typedef void (*tb_trans_cb)(qemu_plugin_id_t id, struct qemu_plugin_tb *tb);
typedef void (*mem_cb)(unsigned int vcpu, qemu_plugin_meminfo_t info, uint64_t vaddr, void *udata);
typedef void (*atexit_cb)(qemu_plugin_id_t id, void *udata);

void qemu_plugin_register_vcpu_tb_trans_cb(qemu_plugin_id_t id, tb_trans_cb cb);
void qemu_plugin_register_vcpu_tb_exec_inline_per_vcpu(struct qemu_plugin_tb *tb, enum qemu_plugin_op op,
                                                       qemu_plugin_u64 entry, uint64_t imm);
size_t qemu_plugin_tb_n_insns(const struct qemu_plugin_tb *tb);
struct qemu_plugin_insn *qemu_plugin_tb_get_insn(const struct qemu_plugin_tb *tb, size_t idx);
const char *qemu_plugin_insn_symbol(const struct qemu_plugin_insn *insn);
void qemu_plugin_register_vcpu_mem_cb(struct qemu_plugin_insn *insn, mem_cb cb, enum qemu_plugin_cb_flags flags,
                                      enum qemu_plugin_mem_rw rw, void *udata);
qemu_plugin_mem_value qemu_plugin_mem_get_value(qemu_plugin_meminfo_t info);
struct qemu_plugin_scoreboard *qemu_plugin_scoreboard_new(size_t element_size);
void *qemu_plugin_scoreboard_find(struct qemu_plugin_scoreboard *score, unsigned int vcpu_index);
void qemu_plugin_register_atexit_cb(qemu_plugin_id_t id, atexit_cb cb, void *udata);

__attribute__((visibility("default"))) int qemu_plugin_version = 4;

/* Stage names by marker stage index (see targets/cortex-m7/src/mark.rs). */
/* Index = `crn_core::pipeline::Stage as u32`; the lookup-table build is index 15. Unused
 * indices have no name and are never reported. */
static const char *const STAGE_NAMES[16] = {"image", "camera", "radar", "rvt", "pool", "mfa", "temporal", "head", "decode", [15] = "lut"};
#define STAGES (sizeof STAGE_NAMES / sizeof STAGE_NAMES[0])
/* Report order: the lookup tables are built before the first frame. */
static const unsigned REPORT_ORDER[] = {15, 0, 1, 2, 3, 4, 5, 6, 7, 8};
#define REPORTED (sizeof REPORT_ORDER / sizeof REPORT_ORDER[0])

/* High half of every marker code. */
#define MARK_MAGIC 0xCA7E0000u
#define MARK_MAGIC_MASK 0xFFFF0000u
/* High half of every span code. */
#define SPAN_MAGIC 0xCA7D0000u
#define MAX_SPANS 4096

static struct qemu_plugin_scoreboard *insns_board;
static const char *marker_symbol = "crn_stage_mark";
static const char *out_path;

/* Single-vCPU firmware: the marker state needs no lock. */
static uint64_t begun_at[STAGES];
static bool open_stage[STAGES];
static uint64_t stage_insns[STAGES];
static uint64_t stage_calls[STAGES];
static uint64_t bad_marks;
/* Open span: its id and start count (spans do not nest). */
static bool span_open;
static uint32_t span_id;
static uint64_t span_begun_at;
static uint32_t span_ids[MAX_SPANS];
static uint64_t span_insns[MAX_SPANS];
static size_t spans;

static uint64_t *insns_of(unsigned int vcpu)
{
    return (uint64_t *)qemu_plugin_scoreboard_find(insns_board, vcpu);
}

static void on_mark(unsigned int vcpu, qemu_plugin_meminfo_t info, uint64_t vaddr, void *udata)
{
    (void)vaddr;
    (void)udata;
    qemu_plugin_mem_value v = qemu_plugin_mem_get_value(info);
    if (v.type == QEMU_PLUGIN_MEM_VALUE_U32 && (v.data.u32 & MARK_MAGIC_MASK) == SPAN_MAGIC) {
        uint32_t id = (v.data.u32 & ~MARK_MAGIC_MASK) >> 1;
        bool end = v.data.u32 & 1;
        uint64_t now = *insns_of(vcpu);
        if (!end && !span_open) {
            span_open = true;
            span_id = id;
            span_begun_at = now;
        } else if (end && span_open && id == span_id && spans < MAX_SPANS) {
            span_ids[spans] = id;
            span_insns[spans] = now - span_begun_at;
            spans++;
            span_open = false;
        } else {
            bad_marks++;
            span_open = false;
        }
        return;
    }
    /* The marker function's other stores (its stack frame) carry no magic. */
    if (v.type != QEMU_PLUGIN_MEM_VALUE_U32 || (v.data.u32 & MARK_MAGIC_MASK) != MARK_MAGIC) {
        return;
    }
    uint32_t stage = (v.data.u32 & ~MARK_MAGIC_MASK) >> 1;
    bool end = v.data.u32 & 1;
    if (stage >= STAGES || STAGE_NAMES[stage] == NULL || open_stage[stage] == !end) {
        bad_marks++;
        return;
    }
    uint64_t now = *insns_of(vcpu);
    if (end) {
        stage_insns[stage] += now - begun_at[stage];
        stage_calls[stage]++;
    } else {
        begun_at[stage] = now;
    }
    open_stage[stage] = !end;
}

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    (void)id;
    size_t n = qemu_plugin_tb_n_insns(tb);
    qemu_plugin_u64 entry = {insns_board, 0};
    qemu_plugin_register_vcpu_tb_exec_inline_per_vcpu(tb, QEMU_PLUGIN_INLINE_ADD_U64, entry, n);
    for (size_t i = 0; i < n; i++) {
        struct qemu_plugin_insn *insn = qemu_plugin_tb_get_insn(tb, i);
        const char *sym = qemu_plugin_insn_symbol(insn);
        if (sym != NULL && strcmp(sym, marker_symbol) == 0) {
            qemu_plugin_register_vcpu_mem_cb(insn, on_mark, QEMU_PLUGIN_CB_NO_REGS, QEMU_PLUGIN_MEM_W, NULL);
        }
    }
}

static void report_at_exit(qemu_plugin_id_t id, void *udata)
{
    (void)id;
    (void)udata;
    FILE *out = stderr;
    if (out_path != NULL) {
        out = fopen(out_path, "w");
        if (out == NULL) {
            fprintf(stderr, "crn_insns: cannot write %s\n", out_path);
            out = stderr;
        }
    }
    for (size_t k = 0; k < REPORTED; k++) {
        unsigned s = REPORT_ORDER[k];
        if (stage_calls[s] > 0) {
            fprintf(out, "STAGE %s insns=%" PRIu64 " calls=%" PRIu64 "\n", STAGE_NAMES[s], stage_insns[s],
                    stage_calls[s]);
        }
    }
    for (size_t k = 0; k < spans; k++) {
        fprintf(out, "SPAN %" PRIu32 " insns=%" PRIu64 "\n", span_ids[k], span_insns[k]);
    }
    fprintf(out, "INSNS total=%" PRIu64 "\n", *insns_of(0));
    if (bad_marks > 0) {
        fprintf(out, "INSNS bad_marks=%" PRIu64 "\n", bad_marks);
    }
    if (out != stderr) {
        fclose(out);
    } else {
        fflush(out);
    }
}

__attribute__((visibility("default"))) int qemu_plugin_install(qemu_plugin_id_t id, const struct qemu_info_t *info,
                                                               int argc, char **argv)
{
    (void)info;
    for (int i = 0; i < argc; i++) {
        const char *a = argv[i];
        if (strncmp(a, "sym=", 4) == 0) {
            marker_symbol = a + 4;
        } else if (strncmp(a, "out=", 4) == 0) {
            out_path = a + 4;
        } else {
            fprintf(stderr, "crn_insns: unknown argument %s (expected sym=NAME or out=FILE)\n", a);
            return -1;
        }
    }
    insns_board = qemu_plugin_scoreboard_new(sizeof(uint64_t));
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
    qemu_plugin_register_atexit_cb(id, report_at_exit, NULL);
    return 0;
}
