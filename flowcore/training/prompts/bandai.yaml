# Prompt phrasings for the Bandai-Namco motion dataset 2 (content x style labels).
#
# A clip labelled (content, style) gets every distinct sentence obtained by filling each template
# with each action phrasing of its content and each manner/subject phrasing of its style (capped
# per clip by flowcore.training.data, chosen deterministically). A style with an empty `subject` list skips
# the {subject} template. Sentences are lower case, present tense,
# third person, like SnapMoGen/HumanML3D captions. Actions that name a side ("left", "right") are
# swapped word-for-word when a clip is mirrored, so keep sides as the plain words left/right.
#
# Keys of `contents` / `styles` are the dataset's labels (cfg/*.txt without the "dataset-2_" prefix).
templates:
  - "a person {action} {manner}"
  - "someone {action} {manner}"
  - "{subject} {action}"

contents:
  walk:
    - "walks forward"
    - "walks straight ahead"
    - "walks forward in a straight line"
  walk-turn-left:
    - "walks forward and turns left"
    - "walks and makes a turn to the left"
    - "turns to the left while walking"
  walk-turn-right:
    - "walks forward and turns right"
    - "walks and makes a turn to the right"
    - "turns to the right while walking"
  run:
    - "runs forward"
    - "runs straight ahead"
    - "jogs forward"
  wave-both-hands:
    - "waves with both hands"
    - "waves both hands in the air"
    - "raises both arms and waves"
  wave-left-hand:
    - "waves with the left hand"
    - "raises the left hand and waves"
    - "waves hello with the left hand"
  wave-right-hand:
    - "waves with the right hand"
    - "raises the right hand and waves"
    - "waves hello with the right hand"
  raise-up-both-hands:
    - "raises both hands"
    - "raises both hands up above the head"
    - "lifts both arms up"
  raise-up-left-hand:
    - "raises the left hand"
    - "raises the left hand up above the head"
    - "lifts the left arm up"
  raise-up-right-hand:
    - "raises the right hand"
    - "raises the right hand up above the head"
    - "lifts the right arm up"

styles:
  active:
    manner: ["energetically", "in an active way", "with a lot of energy"]
    subject: ["an energetic person", "a lively person"]
  elderly:
    manner: ["like an elderly person", "in an elderly way", "slowly and stiffly like an old person"]
    subject: ["an elderly person", "an old person"]
  exhausted:
    manner: ["in an exhausted way", "wearily", "as if exhausted"]
    subject: ["an exhausted person", "a tired person"]
  feminine:
    manner: ["in a feminine way", "in a graceful, feminine manner", "femininely"]
    subject: []
  masculine:
    manner: ["in a masculine way", "in a broad, masculine manner", "with a strong, masculine bearing"]
    subject: []
  normal:
    manner: ["", "normally", "in an ordinary way"]
    subject: ["a person", "someone"]
  youthful:
    manner: ["in a youthful way", "like a young person", "with youthful energy"]
    subject: ["a young person", "a youthful person"]
