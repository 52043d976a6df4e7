# Prompt phrasings for the Bandai-Namco motion datasets 1 and 2 (content x style labels; one label
# vocabulary for both: dataset 1's walk/run/normal/feminine/active mean what dataset 2's do).
#
# A clip labelled (content, style) gets every distinct sentence obtained by filling each template
# with each action phrasing of its content and each manner/subject phrasing of its style (capped
# per clip by flowcore.training.data, chosen deterministically). A style with an empty `subject` list skips
# the {subject} template. Sentences are lower case, present tense,
# third person, like SnapMoGen/HumanML3D captions. Actions that name a side ("left", "right") are
# swapped word-for-word when a clip is mirrored, so keep sides as the plain words left/right.
#
# Keys of `contents` / `styles` are the datasets' labels (cfg/*.txt without the "dataset-N_" prefix).
# Dataset 1's captions were written after looking at its clips (flowreel render --filmstrip): `bye` waves
# goodbye with one hand, `byebye` with big waves of both arms, `call` cups a hand at the mouth and then
# waves someone over, `respond` puts a hand up high, `guide` steps aside and shows the way with an arm.
#
# `heldout` holds phrasings that are NEVER used in training: other templates, action and style words.
# They measure whether the model follows the words people type (flowreel eval judge --phrasing heldout)
# and set the out-of-vocabulary threshold of `flowreel prompts` (flowcore.model.vocabulary).
templates:
  - "a person {action} {manner}"
  - "someone {action} {manner}"
  - "{subject} {action}"
  - "{action} {manner}"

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
  walk-back:
    - "walks backward"
    - "walks backwards"
    - "steps backward"
  walk-left:
    - "sidesteps to the left"
    - "walks sideways to the left"
    - "steps sideways to the left"
  walk-right:
    - "sidesteps to the right"
    - "walks sideways to the right"
    - "steps sideways to the right"
  dash:
    - "sprints forward"
    - "dashes forward"
    - "runs forward as fast as possible"
  bow:
    - "bows"
    - "bows politely"
    - "bends forward in a bow"
  bye:
    - "waves goodbye"
    - "waves goodbye with one hand"
    - "raises a hand and waves goodbye"
  byebye:
    - "waves goodbye with both arms"
    - "waves a big goodbye"
    - "waves both arms over the head to say goodbye"
  guide:
    - "shows the way with an arm"
    - "guides someone, pointing the way"
    - "gestures to show someone where to go"
  call:
    - "calls out to someone"
    - "cups a hand to the mouth and calls out"
    - "calls someone over and waves them in"
  respond:
    - "raises a hand to answer"
    - "puts a hand up high in response"
    - "raises a hand in reply"
  punch:
    - "throws a punch"
    - "punches forward"
    - "punches with a fist"
  kick:
    - "kicks"
    - "kicks forward with one leg"
    - "does a kick"
  slash:
    - "slashes with a sword"
    - "swings a sword in a slash"
    - "makes a slashing motion"
  dance-short:
    - "dances"
    - "does a short dance"
    - "dances in place"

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
  happy:
    manner: ["happily", "in a happy way", "cheerfully"]
    subject: ["a happy person", "a cheerful person"]
  sad:
    manner: ["sadly", "in a sad way", "with a sad, downcast air"]
    subject: ["a sad person", "an unhappy person"]
  angry:
    manner: ["angrily", "in an angry way", "furiously"]
    subject: ["an angry person", "a furious person"]
  proud:
    manner: ["proudly", "like a proud person", "with a proud bearing"]
    subject: ["a proud person"]
  not-confident:
    manner: ["timidly", "without confidence", "shyly and hesitantly"]
    subject: ["a timid person", "an unconfident person"]
  masculinity:
    manner: ["in a masculine way", "in a manly way", "with a strong, masculine bearing"]
    subject: []
  childish:
    manner: ["childishly", "like a child", "in a childish way"]
    subject: ["a child", "a childish person"]
  old:
    manner: ["like an old person", "in an old way", "slowly like an old person"]
    subject: ["an old person", "an aged person"]
  tired:
    manner: ["tiredly", "in a tired way", "as if tired"]
    subject: ["a tired person", "a weary person"]
  musical:
    manner: ["like a musical performer", "theatrically, as in a musical", "in a showy, musical way"]
    subject: ["a musical performer"]
  giant:
    manner: ["like a giant", "with heavy, giant steps", "like a huge, heavy giant"]
    subject: ["a giant"]
  chimpira:
    manner: ["like a thug", "in a swaggering, thuggish way", "like a street punk"]
    subject: ["a thug", "a street punk"]

heldout:
  templates:
    - "the person {action} {manner}"
    - "a man {action} {manner}"
  contents:
    walk: ["strolls ahead", "goes for a walk straight ahead"]
    walk-turn-left: ["turns left", "makes a left turn while walking"]
    walk-turn-right: ["turns right", "makes a right turn while walking"]
    run: ["is running forward", "runs ahead"]
    wave-both-hands: ["waves both arms"]
    wave-left-hand: ["gives a wave with the left hand"]
    wave-right-hand: ["gives a wave with the right hand"]
    raise-up-both-hands: ["puts both arms up"]
    raise-up-left-hand: ["puts the left arm up"]
    raise-up-right-hand: ["puts the right arm up"]
    walk-back: ["moves backwards", "backs away"]
    walk-left: ["shuffles sideways to the left", "moves to the left sideways"]
    walk-right: ["shuffles sideways to the right", "moves to the right sideways"]
    dash: ["sprints ahead at full speed", "races forward"]
    bow: ["takes a bow", "bows down"]
    bye: ["says goodbye with a wave", "waves farewell"]
    byebye: ["waves farewell with both arms", "says a big goodbye with both arms"]
    guide: ["points out the way", "directs someone with an arm"]
    call: ["shouts to someone", "calls to a friend"]
    respond: ["lifts a hand to answer", "answers with a raised hand"]
    punch: ["punches", "hits forward with a fist"]
    kick: ["kicks a leg out", "gives a kick"]
    slash: ["slashes with a blade", "cuts with a sword"]
    dance-short: ["dances a little", "does a little dance"]
  styles:
    active: ["vigorously"]
    elderly: ["like a senior citizen"]
    exhausted: ["as if worn out"]
    feminine: ["in a ladylike way"]
    masculine: ["in a macho way"]
    normal: [""]
    youthful: ["like a teenager"]
    happy: ["joyfully", "in a good mood"]
    sad: ["sorrowfully", "gloomily"]
    angry: ["in a rage", "with anger"]
    proud: ["boastfully", "with pride"]
    not-confident: ["insecurely", "nervously"]
    masculinity: ["in a macho way"]
    childish: ["like a little kid"]
    old: ["like a senior citizen"]
    tired: ["sleepily", "drowsily"]
    musical: ["like a stage performer"]
    giant: ["like a huge giant", "like an ogre"]
    chimpira: ["like a gangster", "like a hoodlum"]
