//! What each method did in crease's own measured comparison, one line per method under the
//! method picker, so that an operator chooses knowing it. The figures are the first screen of
//! issue 25 (`assets/experiments/trousers-pref_1-screen.toml`); docs/experiments.md has the
//! tables, every setting and the command that reproduces them.

use policy::loss::Method;

/// What the figures were measured on, for the line's hover text.
pub const MEASURED_ON: &str = "Measured in the simulator on trousers: winners fold pref_1, \
    losers pref_2, the reference policy was trained on pref_3 (the paper's roles); `cpu` scale \
    (the lite-lowdim preset), one training seed. The first screen: 20 winning demonstrations, \
    20 evaluation runs per policy; the `cpu` run: 60 winners, 10 runs. The same screen on the \
    tshirt kept the order (DDPM 0.48, KTO after DDPM 0.40, RKO with a DDPM term 0.34, KTO at \
    beta 50 0.26). On the sleeves, three training seeds pooled, KTO after DDPM folded 45 of 60 \
    and DDPM trained as many more steps 48 of 60; on the trousers 32 and 31 of 60; on the \
    tshirt 9 (the guard kept its start in every seed) and 20 of 60. The \
    improvement loop on the trousers, three seeds, 3 rounds of 10 taken-over rollouts: DDPM \
    0.21, 0.37, 0.41, 0.43 by round, KTO 0.23, 0.23, 0.23, 0.18. Score: the step-wise fold \
    score, 0 to 1. \
    docs/experiments.md has every setting and the command.";

/// What DDPM guided away from a model of the losers did in the measured comparison.
pub const GUIDED: &str = "Not shown better than DDPM alone at weights up to 0.5, worse from 1: \
    on the trousers (three training seeds, 40 simulator runs each) weight 0.5 folded 56 of 120 \
    against DDPM's 48 (ahead on the seeds it was picked on, behind on 20 others), weight 1 16 \
    of 60 against 19, weight 2 10 of 60.";

/// The method's result in that comparison, in one line.
pub fn line(method: Method) -> &'static str {
    match method {
        Method::Ddpm => {
            "Best measured: 0.78 mean score (16 of 20 runs folded) fine-tuned on the winners \
             from the reference. The default."
        }
        Method::Kto => {
            "No better than DDPM given as many steps: after a DDPM run it folded 45 of 60 on \
             the sleeves (DDPM trained as long 48), 32 of 60 on the trousers (DDPM 31) and 9 \
             of 60 on the tshirt (DDPM 20), three seeds each; in the improvement loop it stayed at 0.23 while DDPM rose to \
             0.43; from the reference 0.33 at beta 50 with marked losers, 0.22 at the paper's \
             beta 12."
        }
        Method::Rko => {
            "Below DDPM in every setting measured: 0.40 with a DDPM term of weight 10, 0.28 at \
             beta 50, 0.09 at the paper's beta 12, 0.03 with whole losing episodes; started \
             from a DDPM run it denoised the winners worse, and the guard kept that run."
        }
        Method::Dpo => {
            "Below DDPM: 0.00 in the `cpu` run (DDPM 0.55 there); with nearest-state pairs its \
             held-out winners' action error rose from 0.10 to 0.30 to 0.38, and the guard kept \
             the starting policy."
        }
        Method::Rpo => {
            "Below DDPM: 0.00 in the `cpu` run (DDPM 0.55 there); with nearest-state pairs it \
             denoised the held-out winners worse from step 250 on, and the guard kept the \
             starting policy."
        }
        Method::RkoNoRw => {
            "Below DDPM: KTO's loss (RKO without its similarity weights), the same 0.06 as KTO \
             in the `cpu` run (DDPM 0.55 there)."
        }
        Method::Distill => {
            "Not a way to learn a preference: it makes the start checkpoint fast. A one-step \
             student of the paper preset took 0.15 to 0.17 of LeRobot's chunk time; two \
             lite-lowdim students scored within 0.06 of their teachers, a lite image student \
             0.16 below after 1000 steps."
        }
    }
}
