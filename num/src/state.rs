//! One walk over a component's training state, used both to save it and to
//! restore it: the same names in the same order both ways, so saving and
//! restoring cannot drift apart. A checkpoint keeps networks as
//! safetensors layers, vectors as 1-D f32 tensors and counters as 16-bit
//! limbs (`nn::counter_to_f32s`), exact where one f32 would round.

use std::collections::BTreeMap;

use crate::nn::{counter_from_f32s, counter_to_f32s, Mlp};
use crate::rng::Rng;

/// Visits every piece of state by name.
pub trait StateVisitor {
    fn net(&mut self, name: &str, net: &mut Mlp) -> Result<(), String>;
    /// A vector of fixed length.
    fn floats(&mut self, name: &str, v: &mut [f32]) -> Result<(), String>;
    /// A vector whose length is part of the state.
    fn vector(&mut self, name: &str, v: &mut Vec<f32>) -> Result<(), String>;
    fn counter(&mut self, name: &str, v: &mut u64) -> Result<(), String>;

    /// A random stream: its four words and its cached normal.
    fn rng(&mut self, name: &str, rng: &mut Rng) -> Result<(), String> {
        let mut words = rng.state_words();
        for (i, w) in words.iter_mut().enumerate() {
            self.counter(&format!("{name}.rng.{i}"), w)?;
        }
        rng.set_state_words(words);
        Ok(())
    }

    fn index_list(&mut self, name: &str, v: &mut Vec<usize>) -> Result<(), String> {
        let mut n = v.len() as u64;
        self.counter(&format!("{name}.len"), &mut n)?;
        v.resize(n as usize, 0);
        for (i, x) in v.iter_mut().enumerate() {
            let mut c = *x as u64;
            self.counter(&format!("{name}.{i}"), &mut c)?;
            *x = c as usize;
        }
        Ok(())
    }
}

/// Collects a component's state.
#[derive(Default)]
pub struct StateSaver {
    pub nets: BTreeMap<String, Mlp>,
    pub tensors: BTreeMap<String, Vec<f32>>,
}

impl StateVisitor for StateSaver {
    fn net(&mut self, name: &str, net: &mut Mlp) -> Result<(), String> {
        self.nets.insert(name.to_string(), net.clone());
        Ok(())
    }
    fn floats(&mut self, name: &str, v: &mut [f32]) -> Result<(), String> {
        self.tensors.insert(name.to_string(), v.to_vec());
        Ok(())
    }
    fn vector(&mut self, name: &str, v: &mut Vec<f32>) -> Result<(), String> {
        self.floats(name, v)
    }
    fn counter(&mut self, name: &str, v: &mut u64) -> Result<(), String> {
        self.tensors.insert(name.to_string(), counter_to_f32s(*v));
        Ok(())
    }
}

/// Writes saved state back; every name must be there with its shape.
pub struct StateRestorer<'a> {
    pub nets: &'a BTreeMap<String, Mlp>,
    pub tensors: &'a BTreeMap<String, Vec<f32>>,
}

impl StateRestorer<'_> {
    fn tensor(&self, name: &str) -> Result<&Vec<f32>, String> {
        self.tensors
            .get(name)
            .ok_or_else(|| format!("the checkpoint holds no {name:?}"))
    }
}

impl StateVisitor for StateRestorer<'_> {
    fn net(&mut self, name: &str, net: &mut Mlp) -> Result<(), String> {
        let saved = self
            .nets
            .get(name)
            .ok_or_else(|| format!("the checkpoint holds no network {name:?}"))?;
        if saved.spec() != net.spec() {
            return Err(format!(
                "network {name:?}: the checkpoint's is {:?}, the config makes {:?}",
                saved.spec().sizes,
                net.spec().sizes
            ));
        }
        net.params_mut().copy_from_slice(saved.params());
        Ok(())
    }
    fn floats(&mut self, name: &str, v: &mut [f32]) -> Result<(), String> {
        let saved = self.tensor(name)?;
        if saved.len() != v.len() {
            return Err(format!(
                "{name:?}: the checkpoint holds {} values, {} expected",
                saved.len(),
                v.len()
            ));
        }
        v.copy_from_slice(saved);
        Ok(())
    }
    fn vector(&mut self, name: &str, v: &mut Vec<f32>) -> Result<(), String> {
        v.clone_from(self.tensor(name)?);
        Ok(())
    }
    fn counter(&mut self, name: &str, v: &mut u64) -> Result<(), String> {
        *v = counter_from_f32s(self.tensor(name)?)
            .ok_or_else(|| format!("{name:?} is not a counter"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_random_stream_resumes_where_it_was_saved() {
        let mut a = Rng::new(3);
        a.normal(); // leaves a cached normal
        let mut saver = StateSaver::default();
        saver.rng("learner", &mut a.clone()).unwrap();
        let mut b = Rng::new(99);
        StateRestorer {
            nets: &saver.nets,
            tensors: &saver.tensors,
        }
        .rng("learner", &mut b)
        .unwrap();
        for _ in 0..10 {
            assert_eq!(a.normal().to_bits(), b.normal().to_bits());
            assert_eq!(a.next_u64(), b.next_u64());
        }
    }

    #[test]
    fn restoring_names_what_is_missing() {
        let saver = StateSaver::default();
        let mut r = StateRestorer {
            nets: &saver.nets,
            tensors: &saver.tensors,
        };
        let err = r.counter("updates", &mut 0).unwrap_err();
        assert!(err.contains("updates"), "{err}");
    }
}
