"""The fixed strings of the StreamVLN dialogue, shared by `dialogue` (which builds the prompts) and `tokenizer`
(whose tiny BPE is trained on them); neither imports the other's internals for them."""

# docs/streamvln_facts.md, "Dialogue template and labels"
SYSTEM_MESSAGE = "You are a helpful assistant."
# docs/streamvln_facts.md, "Dialogue template and labels":
# "<instruction>." (with its period) is replaced by the raw instruction.
INSTRUCTION_SLOT = "<instruction>."
INSTRUCTION_PROMPT = (
    "You are an autonomous navigation assistant. Your task is to <instruction>. Devise an action sequence to "
    "follow the instruction using the four actions: TURN LEFT (←) or TURN RIGHT (→) by 15 degrees, MOVE FORWARD "
    "(↑) by 25 centimeters, or STOP."
)
# docs/streamvln_facts.md, "Dialogue template and labels", "Quirks of the official code":
# training has a colon, the official eval has none.
MEMORY_PHRASES = {
    "train": " These are your historical observations: <memory>.",
    "official_eval": " These are your historical observations <memory>.",
}
PROMPT_STYLES = tuple(MEMORY_PHRASES)
CONJUNCTIONS = (
    "you can see ",
    "in front of you is ",
    "there is ",
    "you can spot ",
    "you are toward the ",
    "ahead of you is ",
    "in your sight is ",
)
