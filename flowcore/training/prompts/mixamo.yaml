# Prompts and split settings for the Mixamo character set ({Character}/{Motion Name}.bvh.gz).
#
# A motion's prompts = its hand-written `descriptions` (when listed; keyed by the *base name*)
# + the `templates` filled with the cleaned file name. Base name: the file name without ".bvh.gz",
# without a copy suffix such as " (1)" and without take numbers ("01", "04", a trailing "1"), so
# "Standing Torch Idle 02" and "Standing Torch Idle 04" share prompts and the same split.
# Cleaning for templates also splits camel case ("KickUp" -> "kick up"), expands `abbreviations`
# token by token and turns the numbers in `degree_numbers` into "N degrees".
# Sides are plain words left/right so that mirrored clips swap them.

# Files that are not motions of the shared set (std_bvh duplicates the rest-pose file).
skip: ["std_bvh"]

# Deterministic splits (flowcore.training.data): every clip of a held-out character is test; motions are
# assigned by a hash of the base name: ~10% test, ~5% val, the rest train. Test wins over val.
split:
  holdout_characters: ["Goblin_m"]   # interior in height, leg and arm proportions of the six
  test_fraction: 0.10
  val_fraction: 0.05

abbreviations:
  "1H": "one-handed"
  "2H": "two-handed"
  "L": "left"
  "R": "right"
  "90L": "90 degrees to the left"
  "90R": "90 degrees to the right"
  "Soccerball": "soccer ball"
  "Freehang": "free hang"
  "Overdraw": "overdraw"

degree_numbers: [45, 90, 135, 180, 270, 360]

templates:
  - "{name}"
  - "a person performs the {name} motion"

descriptions:
  Baseball Pitching: ["a person winds up and throws a baseball pitch", "a pitcher throws a ball overhand"]
  Body Jab Cross: ["a person throws a jab and a cross punch to the body", "a boxer punches low with a jab followed by a cross"]
  Box Turn: ["a boxer turns in a fighting stance"]
  Braced Hang Hop Up: ["a person hanging from a ledge hops up to a higher grip", "a climber hanging on a wall jumps up to the next hold"]
  Catwalk Twist R To Walk 180: ["a model on a catwalk twists to the right and walks back the other way", "a person struts like a model, spins 180 degrees to the right and walks away"]
  Catwalk Walk: ["a person struts forward like a fashion model on a catwalk", "a model walks down the runway"]
  Catwalk Walk Forward Arc 90L: ["a person struts like a runway model along an arc curving 90 degrees to the left", "a model walks forward on a curve to the left"]
  Catwalk Walk Start Turn 180 Right: ["a model starts a catwalk strut by turning 180 degrees to the right", "a person turns around to the right and struts away like a model"]
  Cross Jumps Rotation: ["a person does cross jumps while rotating", "a person jumps, crossing the legs, and turns around"]
  Dancing Running Man: ["a person dances the running man", "a person does the running man dance move in place"]
  Defeat Idle: ["a person stands with slumped shoulders, defeated", "a dejected person hangs the head and waits"]
  Drunk Idle: ["a drunk person sways unsteadily while standing", "a person stands in place, swaying as if drunk"]
  Dual Weapon Combo: ["a person attacks with a weapon in each hand in a combo", "a fighter swings two weapons in a series of strikes"]
  End Plank: ["a person ends a plank and gets up from the floor"]
  Fall B Loop: ["a person falls through the air, flailing the arms and legs", "a person in free fall waves the arms"]
  Fist Pump: ["a person pumps a fist in celebration", "a person celebrates with a fist pump"]
  Football Stance: ["a football player crouches in a ready stance", "a person gets into a football stance"]
  Freehang Drop: ["a person hanging by the hands lets go and drops to the ground"]
  Getting Thrown: ["a person is grabbed and thrown to the ground", "a person gets thrown and falls down"]
  Golf Post Shot: ["a golfer watches the ball after a swing", "a person holds the follow-through after a golf shot"]
  Golf Putt Victory: ["a golfer makes a putt and celebrates", "a person celebrates a successful golf putt"]
  Great Sword Idle: ["a person holds a great sword in an idle stance", "a warrior stands ready with a two-handed sword"]
  Hit On Legs: ["a person is hit on the legs and staggers"]
  Hit Reaction: ["a person reacts to being hit", "a person flinches back after taking a hit"]
  Idle: ["a person stands idle", "a person stands still, shifting weight slightly"]
  Illegal Elbow Punch: ["a person throws an elbow strike", "a fighter swings an elbow at an opponent"]
  Injured Walk Left Turn: ["an injured person limps forward and turns left", "a person limps and turns to the left"]
  Jazz Dancing: ["a person dances jazz", "a person performs jazz dance moves"]
  Jump To Freehang: ["a person jumps up and grabs a ledge, hanging by the hands"]
  Jumping: ["a person jumps up in place", "a person jumps"]
  Kick Up Soccerball: ["a person kicks a soccer ball up and juggles it"]
  Laying Idle: ["a person lies on the ground, resting", "a person lies on the floor"]
  Laying Mild Cough: ["a person lying on the ground coughs"]
  Leaning: ["a person stands leaning on something", "a person leans and waits"]
  Male Sitting Pose: ["a man sits in a relaxed pose", "a person sits still"]
  Male Standing Pose: ["a man stands in a pose", "a person stands still in a pose"]
  Medium Hit To Head: ["a person is hit in the head and recoils"]
  Military Signaling: ["a soldier makes hand signals", "a person gives military hand signals"]
  Open Door Outwards: ["a person pushes a door open", "a person opens a door outwards"]
  Pick Fruit: ["a person reaches up and picks fruit", "a person picks fruit from a tree"]
  Pistol Walk Backward Arc: ["a person walks backward along an arc, aiming a pistol"]
  Pointing: ["a person points at something", "a person points forward with one hand"]
  Praying: ["a person prays", "a person holds the hands together and prays"]
  Pull Plant: ["a person pulls a plant out of the ground", "a person bends down and pulls up a plant"]
  Quick Steps: ["a person takes quick small steps", "a person does quick footwork"]
  Ready Idle: ["a person stands in a ready stance", "a fighter waits in a ready pose"]
  Rejected: ["a person reacts to being rejected", "a person makes a disappointed gesture after a rejection"]
  Rifle Block: ["a person blocks an attack with a rifle"]
  Run Arc Left: ["a person runs along an arc to the left", "a person runs, curving left"]
  Running: ["a person runs forward", "a person is running"]
  Running Slide: ["a person runs and slides on the ground", "a person sprints and slides feet first"]
  Short Right Side Step: ["a person takes a short step to the right", "a person side-steps to the right"]
  Sitting Yell: ["a seated person yells", "a person sitting down shouts angrily"]
  Stand To Freehang: ["a person standing at a ledge drops down into a hang"]
  Standing 1H Cast Spell: ["a person casts a spell with one hand"]
  Standing 1H Magic Attack: ["a person attacks with magic using one hand", "a mage throws a spell forward with one hand"]
  Standing Aim Overdraw: ["a person draws a bow far back and aims"]
  Standing Death Right: ["a person is hit and falls dead to the right"]
  Standing Disarm Underarm: ["a person puts a weapon away under the arm"]
  Standing Draw Arrow: ["a person draws an arrow and nocks it on a bow"]
  Standing Idle: ["a person stands idle", "a person stands and waits"]
  Standing Land To Standing Idle: ["a person lands from a jump and returns to standing"]
  Standing Melee Attack 360 High: ["a person spins around 360 degrees with a high melee strike"]
  Standing Melee Attack Backhand: ["a person strikes with a backhand melee attack"]
  Standing React Death Forward: ["a person is hit and falls forward, dying"]
  Standing React Large From Left: ["a person reacts to a heavy hit from the left", "a person is knocked back by a big blow from the left"]
  Standing React Small From Right: ["a person flinches from a light hit from the right"]
  Standing To Crouched: ["a person crouches down from standing", "a person goes from standing to a crouch"]
  Standing Torch Idle: ["a person stands holding a torch"]
  Standing Torch Jump Running: ["a person holding a torch runs and jumps"]
  Standing Torch Turn Left 90: ["a person holding a torch turns 90 degrees to the left"]
  Standing Turn Right 90: ["a person turns 90 degrees to the right in place"]
  Standing Yell: ["a person stands and yells", "a person shouts angrily"]
  Taking A Pill: ["a person takes a pill and swallows it"]
  Taunt Gesture: ["a person makes a taunting gesture", "a person taunts an opponent"]
  Troca: ["a person performs a capoeira flip"]
  Turn 90 Left: ["a person turns 90 degrees to the left"]
  Wheelbarrow Walk Turn: ["a person pushes a wheelbarrow and turns"]
  Zombie Stand Up: ["a zombie gets up from the ground", "a person rises from the floor like a zombie"]
